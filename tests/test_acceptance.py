"""Acceptance runs at full default settings (slow: `pytest -m slow`)."""

from __future__ import annotations

import pytest

from slfm_cli.core import checkpoint
from slfm_cli.core.config import build
from slfm_cli.core.train import train
from tasks.crossing import crossing_metrics, sample_crossing
from tasks.registry import get_task


def default_crossing(tmp_path, method: str):
    task = get_task("crossing")
    cfg = build("crossing", method, 0, task.defaults())
    train(cfg, task.dataset(cfg, None), tmp_path / method, progress=False)
    samples, _ = sample_crossing(checkpoint.load(tmp_path / method), 0, 2000, 1)
    return crossing_metrics(samples)


@pytest.mark.slow
def test_default_crossing_diagnostic_meets_the_bar(tmp_path):
    slfm = default_crossing(tmp_path, "slfm")
    assert slfm["identity"] >= 0.95 and slfm["composite"] <= 0.05
    nolift = default_crossing(tmp_path, "slfm-nolift")
    assert nolift["identity"] <= 0.6
    assert slfm["energy"] < nolift["energy"]
