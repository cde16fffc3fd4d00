"""Report aggregates: computed from stored rows, with the paper's numbers beside ours."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from slfm_cli.report import build_report
from slfm_cli.report_avoiding import bootstrap_ci, intervention_section, per_seed
from slfm_cli.tables import write_table

LABELLED = {"backend": "d3il", "l3_radius": 0.025, "preset": "cpu"}  # the columns `collect` adds


def episodes(method: str, seed: int, routes: list[str], success: list[bool], steps=80) -> pd.DataFrame:
    n = len(routes)
    return pd.DataFrame({"method": method, "seed": seed, "eval_seed": seed, "episode": np.arange(n),
                         "success": success, "collision": [not s for s in success], "steps": steps,
                         "route": routes, "n_calls": 20, "handles": [np.zeros(20, np.int16)] * n})


def test_per_seed_success_and_entropy_oracle():
    df = pd.concat([episodes("slfm", 0, ["000", "111", "000", "01-"], [True, True, True, False]),
                    episodes("slfm", 1, ["000"] * 4, [True] * 4, steps=[80, 149, 150, 250])]).assign(**LABELLED)
    stats = per_seed(df).set_index("seed")
    # D3IL's evaluation horizon: episodes longer than 149 steps fail there
    assert stats.loc[1, "success_149"] == 0.5 and stats.loc[0, "success_149"] == 0.75
    assert stats.loc[0, "success"] == 0.75 and stats.loc[1, "success"] == 1.0
    p = np.array([2 / 3, 1 / 3])
    assert math.isclose(stats.loc[0, "entropy"], -(p * np.log(p)).sum() / math.log(24))
    assert stats.loc[1, "entropy"] == 0.0 and stats.loc[0, "routes"] == 2


def pairs_table(kind: str, n_states: int, changed: bool, success: bool) -> pd.DataFrame:
    rows = []
    for s in range(n_states):
        rows.append({"method": "slfm", "seed": 0, "state_id": s, "decision_step": 0, "intervention": kind,
                     "handle_a": 0, "handle_b": 1, "route_a": "000", "route_b": "012" if changed else "000",
                     "success_a": success, "success_b": True, "future_sep_m": 0.25 if changed else 0.0})
    return pd.DataFrame(rows).assign(**LABELLED)


def test_intervention_section_metrics_and_paper_values():
    df = pd.concat([pairs_table("change_handle", 10, True, True), pairs_table("same_handle", 10, False, True)])
    text = intervention_section(df)
    change = next(line for line in text.splitlines() if "change_handle" in line)
    assert "0.250 (0.250–0.250) [0.287]" in change  # future separation, CI, paper
    assert "1.000 (1.000–1.000) [0.911]" in change and "[0.578]" in change
    same = next(line for line in text.splitlines() if "| same_handle" in line)
    assert "0.000 (0.000–0.000) [0.000]" in same


def test_bootstrap_interval_is_deterministic_and_brackets_the_mean():
    values = np.r_[np.ones(30), np.zeros(70)]
    clusters = np.arange(100) // 2
    lo, hi = bootstrap_ci(values, clusters, "t")
    assert (lo, hi) == bootstrap_ci(values, clusters, "t")
    assert lo < 0.3 < hi and hi - lo < 0.3


def test_report_writes_markdown_with_reference_rows(tmp_path):
    write_table(episodes("fm", 0, ["000", "123"], [True, True]), tmp_path / "avoiding_episodes-fm-s0.parquet",
                "avoiding_episodes")
    text = build_report([tmp_path], tmp_path)
    assert "D3IL Avoiding results" in text and "| FM | 1 x 2 | 1.000 |" in text
    # a table without a backend column predates backends: labelled as the point mass, preset inferred
    assert "point-mass surrogate backend, level-3 radius 0.025, preset `custom`" in text
    assert "BeT (published, not run here)" in text and "0.747" in text and "IBC" in text
    assert (tmp_path / "report.md").read_text() == text


def test_report_never_mixes_backends_in_a_row(tmp_path):
    for backend, ok in (("d3il", [True, True]), ("pointmass", [False, False])):
        df = episodes("fm", 0, ["000", "123"], ok).assign(backend=backend, l3_radius=0.025)
        write_table(df, tmp_path / f"avoiding_episodes-fm-{backend}.parquet", "avoiding_episodes")
    text = build_report([tmp_path], tmp_path)
    d3il = text.index("D3IL Panda backend")
    pointmass = text.index("point-mass surrogate backend")
    rows = [line for line in text.splitlines() if line.startswith("| FM |")]
    assert len(rows) == 2 and "| 1.000 |" in rows[0] and "| 0.000 |" in rows[1] and d3il < pointmass
