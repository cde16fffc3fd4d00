"""Report aggregates: computed from stored rows, with the paper's numbers beside ours."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from slfm_cli.report import build_report
from slfm_cli.report_avoiding import bootstrap_ci, intervention_section, per_seed
from slfm_cli.tables import write_table


def episodes(method: str, seed: int, routes: list[str], success: list[bool]) -> pd.DataFrame:
    n = len(routes)
    return pd.DataFrame({"method": method, "seed": seed, "eval_seed": seed, "episode": np.arange(n),
                         "success": success, "collision": [not s for s in success], "steps": 80,
                         "route": routes, "n_calls": 20, "handles": [np.zeros(20, np.int16)] * n})


def test_per_seed_success_and_entropy_oracle():
    df = pd.concat([episodes("slfm", 0, ["000", "111", "000", "01-"], [True, True, True, False]),
                    episodes("slfm", 1, ["000"] * 4, [True] * 4)])
    stats = per_seed(df).set_index("seed")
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
    return pd.DataFrame(rows)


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
    assert "BeT (published, not run here)" in text and "0.747" in text and "IBC" in text
    assert (tmp_path / "report.md").read_text() == text
