"""`slfm report` never silently reports fewer tables than its folders hold (issue #13)."""

import os

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.report import collect
from slfm_cli.tables import TableError, write_table


def episodes(seed: int) -> pd.DataFrame:
    return pd.DataFrame({"method": "fm", "seed": seed, "episode": range(3), "success": [True, False, True]})


@pytest.fixture
def results(tmp_path):
    d = tmp_path / "results"
    for seed in (0, 1):
        write_table(episodes(seed), d / f"crossing_samples-fm-s{seed}.parquet", "crossing_samples", {})
    write_table(pd.DataFrame({"epoch": [1, 2], "total": [1.0, 0.5]}), d / "train_log.parquet", "train_log", {})
    pq.write_table(pa.table({"x": [1, 2]}), d / "foreign.parquet")  # valid Parquet, not an slfm table
    return d


def test_readable_tables_are_collected_and_foreign_ones_skipped(results):
    tables = collect([results])
    assert set(tables) == {"crossing_samples"}
    assert sorted(tables["crossing_samples"].seed.unique()) == [0, 1]


def _truncate(d):
    path = d / "crossing_samples-fm-s2.parquet"
    write_table(episodes(2), path, "crossing_samples", {})
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    return path


def _dangling(d):
    path = d / "crossing_samples-fm-s2.parquet"
    os.symlink(d / "gone.parquet", path)
    return path


def _folder(d):
    path = d / "crossing_samples-fm-s2.parquet"
    path.mkdir()
    return path


def _empty(d):
    path = d / "crossing_samples-fm-s2.parquet"
    path.write_bytes(b"")
    return path


def _corrupt_metadata(d):
    path = d / "crossing_samples-fm-s2.parquet"
    table = pa.Table.from_pandas(episodes(2), preserve_index=False)
    pq.write_table(table.replace_schema_metadata({b"slfm": b"{not json"}), path)
    return path


def _unreadable_kind(d):
    path = d / "crossing_samples-fm-s2.parquet"
    table = pa.Table.from_pandas(episodes(2), preserve_index=False)
    pq.write_table(table.replace_schema_metadata({b"slfm": b'["a list"]'}), path)
    return path


BROKEN = {"truncated": (_truncate, "crossing_samples-fm-s2"), "dangling link": (_dangling, "dangling link"),
          "folder": (_folder, "folder"), "empty file": (_empty, "crossing_samples-fm-s2"),
          "corrupt metadata": (_corrupt_metadata, "corrupt slfm metadata"),
          "metadata not a dict": (_unreadable_kind, "corrupt slfm metadata")}


@pytest.mark.parametrize("case", BROKEN)
def test_unreadable_table_fails_loudly_naming_it(results, case):
    make, needle = BROKEN[case]
    path = make(results)
    with pytest.raises(TableError) as e:
        collect([results])
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and needle in msg


@pytest.mark.parametrize("case", ["truncated", "dangling link", "folder"])
def test_cli_report_gives_one_error_line(results, case):
    make, needle = BROKEN[case]
    path = make(results)
    result = CliRunner().invoke(app, ["report", str(results)])
    single_error(result, path.name, needle)
    assert not (results / "report.md").exists()
