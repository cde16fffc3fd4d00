"""Source separation of the handles (protocols/sources.py, `slfm sources`, its report section)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch
from cli_errors import single_error
from tiny import AVOIDING as TINY
from typer.testing import CliRunner

from protocols.sources import source_pairs, state_rows
from slfm_cli.cli import app
from slfm_cli.core import checkpoint
from slfm_cli.core.config import build
from slfm_cli.core.tables import read_table
from slfm_cli.core.train import train
from slfm_cli.report import build_report
from tasks.registry import get_task

runner = CliRunner()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("sources")
    task = get_task("avoiding")
    out = {}
    for name, method, extra in (("slfm", "slfm", {}), ("fm", "fm", {}), ("nolift", "slfm-nolift", {}),
                                ("iso", "slfm", {"sigma_iso": 0.7})):
        cfg = build("avoiding", method, 0, task.defaults(),
                    overrides={**TINY, "model": {**TINY["model"], **extra}})
        train(cfg, task.dataset(cfg, None), root / name, progress=False)
        out[name] = root / name
    return out


def _obs(ck):
    return get_task("avoiding").dataset(ck.cfg, None).obs


def test_state_rows_spread_evenly():
    np.testing.assert_array_equal(state_rows(5, 10), np.arange(5))
    rows = state_rows(1000, 10)
    assert len(rows) == 10 and rows[0] == 0 and rows[-1] == 999 and np.all(np.diff(rows) > 0)


def test_shifts_equal_monte_carlo_of_the_policy_source(runs):
    """The closed forms against the source points `sample` itself builds from shared / redrawn noise."""
    ck = checkpoint.load(runs["slfm"])
    obs = _obs(ck)
    rows = state_rows(len(obs), 3)
    table = source_pairs(ck, obs, rows)
    d_a, n = ck.policy.act_dim, 20_000
    gen = np.random.default_rng(7)  # the test's own draws, for the Monte-Carlo estimate only
    eps, eps2 = (torch.from_numpy(gen.standard_normal((n, d_a))).float() for _ in range(2))
    u = torch.zeros(n)
    for r in table[table.state == rows[1]].itertuples():
        x = torch.from_numpy(ck.obs_norm.encode(obs[[r.state] * n])).float()

        def source(handle, noise, x=x):
            return ck.policy.sample(x, u, noise, handle=torch.full((n,), handle)).source.double()

        a, b, a2, b2 = source(r.handle_a, eps), source(r.handle_b, eps), source(r.handle_a, eps2), source(
            r.handle_b, eps2)
        handle_rms = (b[:, :d_a] - a[:, :d_a]).norm(dim=1).pow(2).mean().sqrt().item()
        noise_ms = ((a2 - a)[:, :d_a].norm(dim=1).pow(2).mean() + (b2 - b)[:, :d_a].norm(dim=1).pow(2).mean()) / 2
        assert handle_rms == pytest.approx(r.handle_shift_rms, rel=0.02)
        assert math.sqrt(noise_ms.item()) == pytest.approx(r.noise_shift_rms, rel=0.02)
        np.testing.assert_allclose((b[:, d_a:] - a[:, d_a:]).norm(dim=1).numpy(), r.lift_gap, rtol=1e-4)


def test_table_invariants(runs):
    ck = checkpoint.load(runs["slfm"])
    obs = _obs(ck)
    table = source_pairs(ck, obs, state_rows(len(obs), 16))
    K = ck.policy.n_handles
    assert len(table) == 16 * K * (K - 1) // 2
    assert (table.handle_a < table.handle_b).all()
    assert table[["pi_a", "pi_b"]].stack().between(0, 1).all()
    assert (table.handle_shift_rms >= table.mean_gap - 1e-6).all()
    assert (table.sigma_a >= ck.cfg.model.sigma_min - 1e-6).all()
    assert table.equals(source_pairs(ck, obs, state_rows(len(obs), 16)))  # no hidden draws
    for _, g in table.groupby("state"):  # the entropy of the weights the pairs list (all K appear in them)
        pi = pd.concat([g.set_index("handle_a").pi_a, g.set_index("handle_b").pi_b]).groupby(level=0).first()
        assert pi.sum() == pytest.approx(1.0, abs=1e-5)
        assert g.pi_entropy.iloc[0] == pytest.approx(-(pi * np.log(pi)).sum() / np.log(K), abs=1e-5)


def test_fixed_scale_and_no_lift(runs):
    iso = checkpoint.load(runs["iso"])
    table = source_pairs(iso, _obs(iso), np.arange(8))
    np.testing.assert_allclose(table[["sigma_a", "sigma_b"]].to_numpy(), 0.7, rtol=1e-6)
    np.testing.assert_allclose(table.handle_shift_rms, table.mean_gap, rtol=1e-6)
    np.testing.assert_allclose(table.noise_shift_rms, 0.7 * math.sqrt(2 * iso.policy.act_dim), rtol=1e-6)
    nolift = checkpoint.load(runs["nolift"])
    assert (source_pairs(nolift, _obs(nolift), np.arange(8)).lift_gap == 0).all()


def test_cli_writes_table_with_provenance(runs, tmp_path):
    result = runner.invoke(app, ["sources", "--checkpoint", str(runs["slfm"]), "--out", str(tmp_path),
                                 "--states", "20"])
    assert result.exit_code == 0, result.output
    df, meta = read_table(tmp_path / "avoiding_sources-slfm-s0.parquet")
    assert meta["kind"] == "avoiding_sources" and meta["config"]["method"] == "slfm" and "commit" in meta
    assert df.state.nunique() == 20 and (df.backend == "pointmass").all()


@pytest.mark.parametrize("args,needle", [(["--states", "0"], "--states"), (["--task", "pusht"], "pusht")])
def test_cli_bad_input(runs, tmp_path, args, needle):
    result = runner.invoke(app, ["sources", "--checkpoint", str(runs["slfm"]), "--out", str(tmp_path), *args])
    single_error(result, needle)
    assert not list(tmp_path.iterdir())


def test_cli_refuses_a_method_without_handles(runs, tmp_path):
    result = runner.invoke(app, ["sources", "--checkpoint", str(runs["fm"]), "--out", str(tmp_path)])
    single_error(result, "no handles")
    assert not list(tmp_path.iterdir())


def test_report_section_from_the_stored_rows(runs, tmp_path):
    result = runner.invoke(app, ["sources", "--checkpoint", str(runs["iso"]), "--out", str(tmp_path / "iso"),
                                 "--states", "10"])
    assert result.exit_code == 0, result.output
    text = build_report([tmp_path / "iso"], tmp_path)
    rows = [line for line in text.split("## Source separation of the handles")[1].splitlines()
            if line.startswith("| SL-FM")]
    iso = pd.read_parquet(tmp_path / "iso" / "avoiding_sources-slfm-s0.parquet")
    assert len(rows) == 1 and f"| {(iso.handle_shift_rms / iso.noise_shift_rms).mean():.3f} |" in rows[0]
    assert "| 0.700 |" in rows[0]  # the fixed source scale


def test_chunk_gap_ratio_beside_the_source_ratio():
    """The protocol's handle / own-noise chunk-gap ratio of the same method and setting, per decision rule."""
    from slfm_cli.report.sources import sources_section

    keys = {"backend": "d3il", "l3_radius": 0.025, "preset": "cpu"}
    sources = pd.DataFrame({"method": "slfm", "seed": 0, "state": [0, 1], "handle_a": 0, "handle_b": 1,
                            "pi_entropy": 0.5, "sigma_a": 0.5, "sigma_b": 0.5, "mean_gap": [1.0, 3.0], "lift_gap": 1.4,
                            "handle_shift_rms": [1.0, 3.0], "noise_shift_rms": 2.0, **keys})
    pairs = pd.DataFrame({"method": "slfm", "seed": 0, "state_id": [0, 0, 1, 1],
                          "intervention": ["change_handle", "same_handle_new_noise"] * 2,
                          "decision_rule": ["depth>=0", "depth>=0", "depth>=0.1", "depth>=0.1"],
                          "first_chunk_gap": [0.003, 0.004, 0.001, 0.004], "route_a": "000", "route_b": "001",
                          "success_a": True, "success_b": True, **keys})
    other = pairs.assign(preset="paper", first_chunk_gap=1.0)  # another setting's rows never enter the ratio
    text = sources_section(pd.concat([sources, sources.assign(preset="paper", mean_gap=0.5, handle_shift_rms=0.5)]),
                           pd.concat([pairs, other]), ["backend", "l3_radius", "preset"], "test")
    rows = [line for line in text.splitlines() if line.startswith("| SL-FM")]
    assert len(rows) == 2 and "`cpu`" in rows[0] and "`paper`" in rows[1]
    assert "| 1.000 |" in rows[0]  # (1/2 + 3/2) / 2
    assert "depth>=0: 0.75; depth>=0.1: 0.25" in rows[0]
    assert "| 0.250 |" in rows[1] and "depth>=0: 1.00; depth>=0.1: 1.00" in rows[1]


def test_separation_figure_points_pair_each_setting_with_its_protocol_rows(tmp_path):
    from slfm_cli.report.protocol import prepare
    from slfm_cli.report.sources import _figure_points, sources_section

    keys = {"backend": "d3il", "l3_radius": 0.025}
    sources = pd.DataFrame({"method": "slfm", "seed": 0, "state": [0, 1, 0, 1], "handle_a": 0, "handle_b": 1,
                            "pi_entropy": 0.5, "sigma_a": 0.5, "sigma_b": 0.5, "mean_gap": 1.0, "lift_gap": 1.4,
                            "handle_shift_rms": [1.0, 3.0, 0.4, 0.4], "noise_shift_rms": 2.0,
                            "preset": ["cpu", "cpu", "cpu + model.sigma_iso=1.0", "cpu + model.sigma_iso=1.0"], **keys})

    def arm(method, kind, preset, changed):
        return pd.DataFrame({"method": method, "seed": 0, "state_id": range(4), "intervention": kind,
                             "decision_rule": "depth>=0", "route_a": "000", "first_chunk_gap": 0.001,
                             "route_b": ["001" if i < changed else "000" for i in range(4)], "success_a": True,
                             "success_b": True, "preset": preset, "window": 5, **keys})
    iso = "cpu + model.sigma_iso=1.0"
    pairs = pd.concat([arm("slfm", "change_handle", "cpu", 3), arm("slfm", "same_handle_new_noise", "cpu", 2),
                       arm("slfm", "change_handle", iso, 1), arm("fm", "noise_resample", "cpu", 2),
                       arm("slfm", "change_handle", "cpu", 0).assign(window=10)])  # another window: not a point
    group = ["backend", "l3_radius", "preset"]
    points = _figure_points(sources.assign(ratio=sources.handle_shift_rms / sources.noise_shift_rms),
                            prepare(pairs), group).set_index(["setting", "arm"])
    assert points.loc[("cpu", "handle"), "mean"] == 0.75 and points.loc[("cpu", "handle"), "ratio"] == 1.0
    assert points.loc[("cpu", "own noise"), "mean"] == 0.5
    assert points.loc[("cpu + model.sigma_iso=1.0", "handle"), "mean"] == 0.25
    assert points.loc[("cpu + model.sigma_iso=1.0", "FM noise"), "mean"] == 0.5  # FM of the base preset
    assert points.loc[("cpu + model.sigma_iso=1.0", "handle"), "ratio"] == pytest.approx(0.2)
    text = sources_section(sources, pairs, group, "test", tmp_path)
    assert (tmp_path / "source_separation.png").stat().st_size > 0 and "source_separation.png" in text
