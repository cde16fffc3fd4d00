"""The sensitivity section: one varied key per panel, the base preset's value among the points."""

from __future__ import annotations

import numpy as np
import pandas as pd

from slfm_cli.report.sensitivity import base_value, sensitivity_points, sensitivity_section, single_change


def episodes(preset: str, rate: float, seeds=(0, 1)) -> pd.DataFrame:
    n = 20
    return pd.concat([pd.DataFrame({"method": "slfm", "seed": s, "episode": np.arange(n),
                                    "success": np.arange(n) < rate * n, "collision": False, "steps": 80,
                                    "route": ["000", "111"] * (n // 2)}) for s in seeds]).assign(
        backend="d3il", l3_radius=0.025, preset=preset)


def pairs(method: str, kind: str, preset: str, changed: float, rule: str) -> pd.DataFrame:
    n = 20
    return pd.DataFrame([{"method": method, "seed": s, "state_id": i, "decision_rule": rule, "decision_depth": 0.0,
                          "decision_step": 20, "intervention": kind, "handle_a": 0, "handle_b": 1, "route_a": "000",
                          "route_b": "012" if i < changed * n else "000", "success_a": True, "success_b": True,
                          "future_sep_m": 0.1, "entropy_threshold": 0.0, "min_prefix_calls": 0, "window": 5,
                          "backend": "d3il", "l3_radius": 0.025, "preset": preset} for s in (0, 1) for i in range(n)])


def test_single_change_and_the_base_value():
    assert single_change("cpu + model.sigma_min=0.1") == ("cpu", "model.sigma_min", "0.1")
    assert single_change("cpu") is None and single_change("cpu + a.b=1, c.d=2") is None
    assert base_value("cpu", "model.sigma_min") == "0.5" and base_value("paper", "model.n_handles") == "4"


def test_points_hold_every_value_with_its_contrast_against_the_base_fm(tmp_path):
    eps = pd.concat([episodes("cpu", 0.8), episodes("cpu + model.sigma_min=0.1", 0.9),
                     episodes("cpu + model.sigma_min=0.25", 0.5, seeds=(0,))])
    iv = pd.concat([pairs("slfm", "change_handle", "cpu", 0.5, r) for r in ("depth>=-0.15", "depth>=0.03")]
                   + [pairs("slfm", "change_handle", "cpu + model.sigma_min=0.1", 0.9, "depth>=-0.15")]
                   + [pairs("fm", "noise_resample", "cpu", 0.5, r) for r in ("depth>=-0.15", "depth>=0.03")])
    points = sensitivity_points(eps, iv)
    assert points.value.tolist() == ["0.1", "0.25", "0.5"] and points.key.unique().tolist() == ["model.sigma_min"]
    by = points.set_index("value")
    assert by.loc["0.1", "success"] == 0.9 and by.loc["0.25", "seeds"] == 1 and by.loc["0.5", "preset"] == "cpu"
    assert np.isclose(by.loc["0.1", "depth>=-0.15"], 0.4) and np.isclose(by.loc["0.5", "depth>=0.03"], 0.0)
    assert np.isnan(by.loc["0.1", "depth>=0.03"])  # no SL-FM rows at that depth for the varied setting
    assert "cost" not in points.columns  # a deployment's wall time is its machine's, not the setting's
    text = sensitivity_section(eps, iv, tmp_path)
    assert "| d3il | `model.sigma_min` | 0.5 (base) | 2 |" in text and "(one seed)" in text
    assert "Deploy s" not in text
    assert (tmp_path / "sensitivity.png").stat().st_size > 0


def test_rate_and_entropy_intervals_stay_within_zero_and_one():
    """Two seeds that disagree: a t-interval over them would leave [0, 1]; the bootstrap over seeds and episodes
    cannot, and a seed's entropy is recomputed on every resample."""
    one_route = episodes("cpu", 1.0).assign(route="000")
    spread = episodes("cpu + loss.alpha=0", 1.0)
    spread.loc[spread.seed == 0, "route"] = "000"
    spread.loc[spread.seed == 1, "route"] = ["000", "012", "123", "101"] * ((spread.seed == 1).sum() // 4)
    points = sensitivity_points(pd.concat([one_route, spread]), None)
    for metric in ("success", "entropy"):
        assert (points[f"{metric}_lo"] >= 0).all() and (points[f"{metric}_hi"] <= 1).all()
        assert (points[f"{metric}_lo"] <= points[metric] + 1e-12).all()
        assert (points[metric] <= points[f"{metric}_hi"] + 1e-12).all()
    varied = points.set_index("value").loc["0"]
    assert varied.entropy_lo == 0.0 and varied.entropy_hi > 0.3  # a resample of seed 0 alone has one route


def test_no_section_without_a_varied_setting(tmp_path):
    assert sensitivity_section(episodes("cpu", 0.8), None, tmp_path) == ""
    assert sensitivity_section(episodes("cpu", 0.8).assign(method="fm"), None, tmp_path) == ""  # no SL-FM rows
    assert not (tmp_path / "sensitivity.png").exists()


def test_collect_shares_a_deployments_recorded_time_over_its_episodes(tmp_path):
    import shutil
    from pathlib import Path

    from slfm_cli.core.tables import read_table
    from slfm_cli.report.loading import collect

    table = Path(__file__).parents[1] / "results" / "avoiding-d3il-dp" / "avoiding_episodes-dp-s0.parquet"
    shutil.copy(table, tmp_path / table.name)
    rows = collect([tmp_path])["avoiding_episodes"]
    total = read_table(table)[1]["timing"]["total_s"]
    assert len(rows) == 480 and np.isclose(rows.deploy_s_per_episode.sum(), total)
