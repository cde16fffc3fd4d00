"""Every registered method through the same train -> deploy -> intervene path, and the pieces
each baseline overrides (source, coupling, field conditioning)."""

from __future__ import annotations

import inspect

import numpy as np
import pandas as pd
import pytest
import torch
from tiny import avoiding_intervene

from protocols.deploy import deploy
from protocols.intervene import parse_pairs
from slfm_cli.core import checkpoint, clustering
from slfm_cli.core.config import build
from slfm_cli.core.method_contract import TrainDraws
from slfm_cli.core.methods import BUILTIN_METHODS, build_policy, method_class
from slfm_cli.core.policy import FlowPolicy
from slfm_cli.core.train import train
from tasks.avoiding_pointmass import PointMassPhysics
from tasks.avoiding_task import AvoidingTask
from tasks.crossing import crossing_metrics, sample_crossing
from tasks.registry import get_task

# the flow-matching family (Diffusion Policy, `dp`, shares the contract but not the field or the lift)
FLOW_METHODS = [m for m in BUILTIN_METHODS if issubclass(method_class(m), FlowPolicy)]
TINY = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
        "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1}}


def tiny_run(tmp_path, task: str, method: str, extra: dict | None = None):
    overrides = {**TINY, **(extra or {})}
    cfg = build(task, method, 0, get_task(task).defaults(), overrides=overrides)
    out = tmp_path / f"{task}-{method}"
    train(cfg, get_task(task).dataset(cfg, None), out, progress=False)
    return checkpoint.load(out, expect_task=task)


@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow) if m == "dp-unet-ddpm" else m
                                    for m in BUILTIN_METHODS])  # dp-unet-ddpm: dp-unet's net, dp-ddpm's sampler
def test_every_method_trains_deploys_and_intervenes(tmp_path, method):
    ck = tiny_run(tmp_path, "crossing", method, {"data": {"n_samples": 128}})
    samples, paths = sample_crossing(ck, 0, 32, 4)
    metrics = crossing_metrics(samples)
    assert np.isfinite(metrics["energy"]) and 0 <= metrics["composite"] <= 1
    assert (samples.kind == "forced").any() == ck.policy.has_handles

    ck = tiny_run(tmp_path, "avoiding", method, {"data": {"source": "scripted", "n_demos": 24}})
    task = AvoidingTask()
    episodes, steps, timing = deploy(ck, task, task.on_physics(PointMassPhysics()), 0, 6, progress=False)
    assert len(episodes) == 6 and episodes.route.str.len().eq(3).all()
    for handles in episodes.handles:
        assert ((handles >= 0) & (handles < ck.policy.n_handles)).all()
    target, _ = avoiding_intervene(ck, PointMassPhysics(), tmp_path / "iv", method, pairs=parse_pairs(
        "0-1", ck.cfg.model.n_handles), window=2, n_states=2, entropy_threshold=0.0, candidates=4, chunk=1)
    table = pd.read_parquet(target)
    controls = table[table.intervention.isin(["same_handle", "same_noise"])]
    assert (controls.future_sep_m == 0.0).all() and (controls.route_a == controls.route_b).all()
    expected = ck.policy.change_kind if ck.policy.has_handles else "noise_resample"
    handle_free = {"fm", "cpd", "dp", "dp-ddpm", "dp-unet", "dp-unet-ddpm"}
    assert expected == ("noise_resample" if method in handle_free
                        else {"z-field": "change_z"}.get(method, "change_handle"))
    assert (table.intervention == expected).any()


def test_no_field_signature_takes_a_handle():
    params = list(inspect.signature(FlowPolicy.velocity).parameters)
    assert params == ["self", "x", "t", "h"]
    assert len(FLOW_METHODS) == 7
    for cls in map(method_class, FLOW_METHODS):
        assert cls.velocity is FlowPolicy.velocity  # no variant rewires the field itself


def _policy(method: str, act_dim: int = 3, K: int = 3):
    cfg = build("avoiding", method, 0, {}, overrides={"model": {"width": 8, "depth": 1, "head_depth": 0,
                                                                  "n_handles": K}})
    return build_policy(cfg, 4, act_dim)


@pytest.mark.parametrize("method", FLOW_METHODS)
def test_only_slfm_has_the_lift_coordinate(method):
    assert _policy(method, K=3).lift_dim == (3 if method == "slfm" else 0)  # d_g = K for SL-FM


def test_z_field_conditions_on_the_handle_and_slfm_does_not():
    h = torch.randn(5, 8)
    z0, z1 = torch.zeros(5, dtype=torch.long), torch.ones(5, dtype=torch.long)
    zf = _policy("z-field")
    assert not torch.equal(zf.field_condition(h, z0), zf.field_condition(h, z1))
    sl = _policy("slfm")
    assert torch.equal(sl.field_condition(h, z0), sl.field_condition(h, z1))


def test_cpd_is_one_learned_gaussian_without_handles():
    p = _policy("cpd")
    assert p.n_handles == 1 and not p.has_handles and p.lift_dim == 0
    obs, a = torch.randn(16, 4), torch.randn(16, 3)
    draws = TrainDraws(eps=torch.randn(16, 1, 3), t=torch.rand(16, 1), handle_u=torch.rand(16))
    out = p.loss(obs, a, draws)
    assert "src" in out.parts and "anchor" not in out.parts


def _clustered(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[4.0, 0.0], [-4.0, 0.0], [0.0, 4.0]])
    labels = torch.arange(300) % 3
    return (centres[labels] + 0.3 * torch.randn(300, 2, generator=g)).double(), labels, centres


def test_mm_fm_fits_a_global_mixture_and_pairs_each_action_with_its_own_component():
    x, labels, centres = _clustered()
    p = _policy("mm-fm", act_dim=2)
    p.fit_source(x.float(), seed=0)
    assert torch.allclose(p.global_logits.exp().sum(), torch.tensor(1.0))
    # every true centre has a fitted component within 0.2
    d = torch.cdist(centres.double(), p.global_means.double())
    assert (d.min(1).values < 0.2).all()
    src = p.source(torch.zeros(300, 8))
    from slfm_cli.core.policy import mixture_log_prob

    r = p.coupling(x.float(), mixture_log_prob(x.float(), src))
    assert torch.equal(r.sum(-1), torch.ones(300))  # hard one-hot
    own = r.argmax(-1)
    # the pairing agrees with the true clusters up to relabelling
    for j in range(3):
        assert own[labels == j].unique().numel() == 1


def test_modal_coupling_uses_fixed_anchors_and_the_cheapest_pairing():
    x, labels, _ = _clustered()
    p = _policy("modal-coupling", act_dim=2)
    p.fit_source(x.float(), seed=0)
    anchors = clustering.fixed_anchors(3, 2, p.ANCHOR_RADIUS, 0)
    assert np.allclose(p.global_means.numpy(), anchors, atol=1e-6)  # not fitted to the data
    assert torch.allclose(p.global_sigma, torch.full((3,), p.ANCHOR_SIGMA))
    centres = p.cluster_centres.double().numpy()
    pairing = p.cluster_to_handle.numpy()
    cost = lambda perm: sum(((centres[j] - anchors[perm[j]]) ** 2).sum() for j in range(3))  # noqa: E731
    import itertools

    assert cost(pairing) <= min(cost(q) for q in itertools.permutations(range(3))) + 1e-12


def test_kmeans_and_gmm_recover_separated_clusters():
    x, labels, centres = _clustered(1)
    got, lab = clustering.kmeans(x.numpy(), 3, seed=0)
    assert np.sort(np.linalg.norm(got[:, None] - centres.numpy()[None], axis=-1).min(1)).max() < 0.2
    assert len(set(zip(lab, labels.numpy(), strict=True))) == 3  # a relabelling, nothing mixed
    gmm = clustering.fit_isotropic_gmm(x.numpy(), 3, seed=0)
    assert np.allclose(np.sort(gmm.weights), [1 / 3] * 3, atol=0.02)
    assert np.allclose(gmm.sigma, 0.3, atol=0.06)


def test_sweep_jobs_are_the_single_commands(tmp_path):
    from slfm_cli.sweep import SweepJob

    job = SweepJob("avoiding", "slfm", 2, tmp_path / "runs", tmp_path / "res", "cpu", ("model.width=64",), 480,
                   False, 100)
    (train, _), (deploy, table), (intervene_cmd, iv_table) = job.steps()
    assert train[train.index("--out") + 1] == str(tmp_path / "runs" / "slfm-s2")
    assert train[train.index("--preset") + 1] == "cpu" and "--resume" in train and "model.width=64" in train
    assert train[train.index("--seed") + 1] == "2" and train[train.index("--method") + 1] == "slfm"
    assert "train" in train and "deploy" in deploy and "intervene" in intervene_cmd
    assert deploy[deploy.index("--checkpoint") + 1] == str(tmp_path / "runs" / "slfm-s2")
    assert "--no-trajectories" in deploy and table.name == "avoiding_episodes-slfm-s2.parquet"
    assert intervene_cmd[intervene_cmd.index("--states") + 1] == "100"
    assert iv_table.name == "avoiding_interventions-slfm-s2.parquet"
    assert intervene_cmd[intervene_cmd.index("--window") + 1] == "5" and "--decision" not in intervene_cmd
    # the settings sweep's protocol: the depth rule, another window, no entropy threshold
    depth_job = SweepJob("avoiding", "slfm", 2, tmp_path / "runs", tmp_path / "res", "cpu", (), 480, False, 100,
                         intervene_window=10, intervene_depths="-0.15,0.03", intervene_entropy_threshold=0.0)
    _, _, (cmd, table) = depth_job.steps()
    assert cmd[cmd.index("--window") + 1] == "10" and cmd[cmd.index("--decision") + 1] == "depth"
    assert "--depths=-0.15,0.03" in cmd and cmd[cmd.index("--entropy-threshold") + 1] == "0.0"
    assert table.name == "avoiding_interventions-slfm-s2-depth.parquet"  # the name slfm intervene gives it


def test_local_sweep_runs_resumes_and_reports(tmp_path):
    from typer.testing import CliRunner

    from slfm_cli.cli import app

    args = ["sweep", "--task", "crossing", "--methods", "slfm,fm", "--seeds", "0", "--runs", str(tmp_path / "runs"),
            "--results", str(tmp_path / "res"), "--set", "train.epochs=1", "--set", "data.n_samples=64",
            "--set", "model.width=16"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    tables = sorted(p.name for p in (tmp_path / "res").glob("*.parquet"))
    assert tables == ["crossing_paths-fm-s0.parquet", "crossing_paths-slfm-s0.parquet",
                      "crossing_samples-fm-s0.parquet", "crossing_samples-slfm-s0.parquet"]
    assert (tmp_path / "res" / "report.md").exists()
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "res").glob("*.parquet")}
    again = CliRunner().invoke(app, args + ["--no-report"])
    assert again.exit_code == 0, again.output
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "res").glob("*.parquet")} == stamp  # nothing redone


def test_sweep_without_ray_is_one_clear_error(tmp_path, monkeypatch):
    import builtins

    from typer.testing import CliRunner

    from slfm_cli.cli import app

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("no ray")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    result = CliRunner().invoke(app, ["sweep", "--runs", str(tmp_path), "--results", str(tmp_path),
                                      "--address", "ray://nowhere:10001"])
    assert result.exit_code == 1 and result.stderr.strip().startswith("error: slfm sweep --address runs on Ray")
    result = CliRunner().invoke(app, ["sweep", "--runs", str(tmp_path), "--results", str(tmp_path),
                                      "--methods", "slfm,nope"])
    assert result.exit_code == 1 and "nope" in result.stderr
