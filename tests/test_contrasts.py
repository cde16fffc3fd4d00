"""A contrast the report prints compares like with like: the same rule definition and comparable
decision states, or it says "not comparable" instead of a verdict."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from protocols.intervene import InterveneConfig, parse_pairs
from slfm_cli.report.protocol import (
    DECISION_STEP_TOLERANCE,
    OPEN_SHARE_TOLERANCE,
    comparability,
    intervention_section,
    prepare,
)
from tasks.avoiding_task import DEFAULT_ENTROPY_THRESHOLD, AvoidingTask

LABELLED = {"backend": "d3il", "l3_radius": 0.025, "preset": "cpu", "window": 5}


def pairs(method: str, kind: str, n: int, steps, open_l1: float, open_l2: float, changed: float,
          threshold: float, seed: int = 0) -> pd.DataFrame:
    """n matched states at depth 0.03; the first open_l1 / open_l2 share of them still open at L1 / L2."""
    rows = []
    step_values = np.broadcast_to(np.asarray(steps), (n,))
    for s in range(n):
        digits = ("-" if s < round(open_l1 * n) else "0") + ("-" if s < round(open_l2 * n) else "1") + "-"
        rows.append({"method": method, "seed": seed, "state_id": s, "decision_rule": "depth>=0.03",
                     "decision_depth": 0.03, "decision_step": int(step_values[s]), "route_at_decision": digits,
                     "intervention": kind, "handle_a": 0, "handle_b": 1, "route_a": "000",
                     "route_b": "012" if s < round(changed * n) else "000", "success_a": True, "success_b": True,
                     "future_sep_m": 0.1, "entropy_threshold": threshold, "min_prefix_calls": 0})
    return pd.DataFrame(rows).assign(**LABELLED)


def contrast_line(text: str, label: str = "SL-FM handle − FM noise") -> str:
    return next(line for line in text.splitlines() if line.startswith(f"| {label}"))


def test_the_depth_rule_defaults_to_no_entropy_test_and_the_band_rule_keeps_its_own():
    task = AvoidingTask()
    assert task.protocol({"decision": "depth", "depths": "0.03"}).entropy_threshold == 0.0
    assert task.protocol({}).entropy_threshold == 0.5 == DEFAULT_ENTROPY_THRESHOLD["band"]
    config = InterveneConfig(pairs=parse_pairs("all", 4), entropy_threshold=0.3,
                             task_options=task.protocol({"decision": "depth", "depths": "0.03"}).options)
    assert config.to_dict()["entropy_threshold"] == 0.3 and config.to_dict()["depths"] == (0.03,)


def test_the_planted_biased_contrast_is_not_comparable():
    """The case a new user met: SL-FM decided where its handle weights were entropic (threshold 0.5, median
    step 32, 1% open at level 1, 54% at level 2), FM at median step 20 with 7% open at level 1. The report
    printed "-0.191 (-0.281 to -0.101, noise more)"; now both sides' states and no verdict."""
    slfm = pairs("slfm", "change_handle", 100, 32, 0.01, 0.54, changed=0.3, threshold=0.5)
    fm = pairs("fm", "noise_resample", 100, 20, 0.07, 0.0, changed=0.5, threshold=0.5)  # FM: no prior, counts 0
    text = intervention_section(pd.concat([slfm, fm]))
    line = contrast_line(text)
    assert "not comparable" in line and "noise more" not in line and "handle more" not in line
    assert "H>=0.5 ln K vs H>=0 ln K" in line
    assert "step 32, open 0.01/0.54/1.00 / step 20, open 0.07/0.00/1.00" in line
    # the per-method rows name each side's definition
    assert "| SL-FM | change_handle | H>=0.5 ln K |" in text and "| FM | noise_resample | H>=0 ln K |" in text


def test_equal_definitions_but_far_apart_decision_states_are_not_comparable():
    slfm = pairs("slfm", "change_handle", 50, 20 + DECISION_STEP_TOLERANCE + 1, 0.0, 0.2, changed=1.0, threshold=0)
    fm = pairs("fm", "noise_resample", 50, 20, 0.0, 0.2, changed=0.0, threshold=0)
    assert "median decision steps 26 vs 20" in contrast_line(intervention_section(pd.concat([slfm, fm])))
    open_far = pairs("slfm", "change_handle", 50, 20, 0.0, 0.2 + OPEN_SHARE_TOLERANCE + 0.04, changed=1.0,
                     threshold=0)
    line = contrast_line(intervention_section(pd.concat([open_far, fm])))
    assert "open shares differ" in line and "L2 0.34 vs 0.20" in line


def test_comparable_decision_states_get_their_verdict_and_both_summaries():
    slfm = pairs("slfm", "change_handle", 50, 36, 0.0, 0.20, changed=1.0, threshold=0)
    fm = pairs("fm", "noise_resample", 50, 32, 0.0, 0.12, changed=0.0, threshold=0)  # within both tolerances
    line = contrast_line(intervention_section(pd.concat([slfm, fm])))
    assert "+1.000 (+1.000–+1.000, handle more)" in line
    assert "step 36, open 0.00/0.20/1.00 / step 32, open 0.00/0.12/1.00" in line


def test_rows_of_different_definitions_never_pool():
    """Two SL-FM tables of one seed intervened with other thresholds: two rows, and the contrast refuses."""
    a = pairs("slfm", "change_handle", 20, 20, 0.0, 0.2, changed=1.0, threshold=0.0)
    b = pairs("slfm", "change_handle", 20, 20, 0.0, 0.2, changed=0.0, threshold=0.5)
    fm = pairs("fm", "noise_resample", 20, 20, 0.0, 0.2, changed=0.0, threshold=0.0)
    text = intervention_section(pd.concat([a, b, fm]))
    rows = [line for line in text.splitlines() if line.startswith("| SL-FM | change_handle |")]
    assert len(rows) == 2 and "H>=0 ln K" in rows[0] and "H>=0.5 ln K" in rows[1]
    assert "| 20 | 20 |" in rows[0]  # episodes and states of one definition only
    assert "not comparable: rule definitions differ (H>=0 ln K; H>=0.5 ln K vs H>=0 ln K)" in contrast_line(text)


def test_within_handle_noise_shares_the_handle_rows_states():
    slfm = pairs("slfm", "change_handle", 30, 24, 0.1, 0.6, changed=1.0, threshold=0.5)
    own = pairs("slfm", "same_handle_new_noise", 30, 24, 0.1, 0.6, changed=0.0, threshold=0.5)
    line = contrast_line(intervention_section(pd.concat([slfm, own])), "SL-FM handle − SL-FM within-handle")
    assert "handle more" in line


@pytest.mark.parametrize("kind", ["noise_resample", "same_noise"])
def test_a_method_without_a_handle_prior_counts_as_threshold_zero(kind):
    rows = prepare(pairs("fm", kind, 3, 20, 0, 0, changed=0, threshold=0.5))
    assert (rows.entropy_threshold == 0.0).all()
    old = pairs("slfm", "change_handle", 3, 20, 0, 0, changed=0, threshold=0.5).drop(
        columns=["entropy_threshold", "min_prefix_calls"])
    assert (prepare(old).entropy_threshold == 0.5).all()  # a table from before the column: the band default


def test_comparability_is_symmetric_in_its_verdict():
    a = prepare(pairs("slfm", "change_handle", 10, 20, 0.0, 0.5, changed=1, threshold=0))
    b = prepare(pairs("fm", "noise_resample", 10, 40, 0.0, 0.5, changed=0, threshold=0))
    assert (comparability(a, b) is None) == (comparability(b, a) is None) is False
    assert comparability(a, a) is None
