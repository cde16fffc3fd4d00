"""The tables every evaluation command writes, regenerated from tiny seeded runs and compared with the golden
tables recorded before the task contract (tests/golden/record.py): the generic protocols must write every
built-in task's tables row for row as the task-specific code did, in the same columns. Bit identity is a
property of one CPU kind: on the recording kind the rows must be equal exactly; on another, floats within
1e-6 and every other column exactly."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.provenance import machine
from slfm_cli.core.tables import read_table

GOLDEN = Path(__file__).resolve().parent / "golden"
sys.path.insert(0, str(GOLDEN))
import record  # noqa: E402  (the recorder's runs and commands are the test's)

# columns added since the recording, and what its runs hold there
ADDED = {"far_actions": 0, "unstable": False, "tail_noise": "stream"}


def _compare(name: str, got: pd.DataFrame, want: pd.DataFrame) -> None:
    added = [c for c in ADDED if c in got.columns and c not in want.columns]
    for column in added:
        assert (got[column] == ADDED[column]).all(), f"{name}: {column}"
    got = got.drop(columns=added)
    assert list(got.columns) == list(want.columns), f"{name}: columns {list(got.columns)} != {list(want.columns)}"
    same_kind = json.loads((GOLDEN / "machine.json").read_text()) == machine()
    pd.testing.assert_frame_equal(got, want, check_exact=same_kind, rtol=1e-6, atol=0, obj=name)


@pytest.mark.parametrize("task", list(record.COMMANDS))
def test_every_table_regenerates_row_for_row(task, tmp_path):
    runner = CliRunner()
    root, out = tmp_path / "runs", tmp_path / "out"
    record.train_runs(root, task, runner, app)
    record.run_commands(root, out, task, runner, app)
    for name, _ in record.COMMANDS[task]:
        got, meta = read_table(out / name)
        want, want_meta = read_table(GOLDEN / name)
        _compare(name, got, want)
        assert meta["kind"] == want_meta["kind"] and meta["config"] == want_meta["config"], name
