"""`slfm report` never silently reports fewer tables than its folders hold."""

import os

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.tables import TableError, write_table
from slfm_cli.report import collect


def episodes(seed: int) -> pd.DataFrame:
    """A crossing_samples table with the columns the report reads."""
    return pd.DataFrame({"method": "fm", "seed": seed, "kind": "free", "handle": -1, "sample": range(3),
                         "a_x": [0.1, -0.2, 0.3], "a_y": [0.5, 0.4, -0.1]})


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


# --- tables that read but are not a run's output: foreign columns, no rows, bad config metadata ---

AVOIDING_EPISODES = {"method": ["fm"], "seed": [0], "episode": [0], "success": [True], "collision": [False],
                     "steps": [80], "route": ["000"]}
INTERVENTIONS = {"method": ["fm"], "seed": [0], "state_id": [0], "intervention": ["change_handle"],
                 "handle_a": [0], "handle_b": [1], "route_a": ["000"], "route_b": ["012"], "success_a": [True],
                 "success_b": [True], "future_sep_m": [0.2]}
CROSSING = {"method": ["fm"], "seed": [0], "kind": ["free"], "handle": [-1], "a_x": [0.1], "a_y": [0.2]}
KINDS = {"avoiding_episodes": AVOIDING_EPISODES, "avoiding_interventions": INTERVENTIONS,
         "crossing_samples": CROSSING}


@pytest.mark.parametrize("kind", KINDS)
def test_each_required_column_missing_is_named(tmp_path, kind):
    for column in KINDS[kind]:
        d = tmp_path / f"{kind}-{column}"
        path = d / f"{kind}-fm-s0.parquet"
        write_table(pd.DataFrame(KINDS[kind]).drop(columns=[column]), path, kind, {})
        with pytest.raises(TableError) as e:
            collect([d])
        msg = str(e.value)
        assert "\n" not in msg and str(path) in msg and f"column(s) {column}" in msg


@pytest.mark.parametrize("kind", KINDS)
def test_complete_tables_of_each_kind_are_collected(tmp_path, kind):
    write_table(pd.DataFrame(KINDS[kind]), tmp_path / f"{kind}-fm-s0.parquet", kind, {})
    assert len(collect([tmp_path])[kind]) == 1


@pytest.mark.parametrize("kind", KINDS)
def test_table_without_rows_is_named(tmp_path, kind):
    path = tmp_path / f"{kind}-fm-s0.parquet"
    write_table(pd.DataFrame(KINDS[kind]).iloc[:0], path, kind, {})
    with pytest.raises(TableError, match="no rows") as e:
        collect([tmp_path])
    assert str(path) in str(e.value)


def _episodes_with_config(d, config):
    path = d / "avoiding_episodes-fm-s1.parquet"
    write_table(pd.DataFrame(AVOIDING_EPISODES), path, "avoiding_episodes", config)
    return path


@pytest.mark.parametrize("config", [["a", "list"], "text", {"data": [1]}, {"model": "wide"},
                                    {"data": {"execute_steps": "many"}}, {"data": {"execute_steps": [1]}}])
def test_avoiding_table_with_a_config_of_the_wrong_shape_is_named(tmp_path, config):
    path = _episodes_with_config(tmp_path, config)
    with pytest.raises(TableError, match="corrupt slfm metadata") as e:
        collect([tmp_path])
    assert str(path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("case", ["foreign columns", "no rows", "config a list", "metadata a string"])
def test_cli_report_of_a_wrong_table_is_one_line_and_writes_nothing(results, case):
    path = results / "avoiding_episodes-fm-s0.parquet"
    if case == "foreign columns":
        write_table(pd.DataFrame(AVOIDING_EPISODES).drop(columns=["route", "success"]), path, "avoiding_episodes")
        needle = "success, route"
    elif case == "no rows":
        write_table(pd.DataFrame(AVOIDING_EPISODES).iloc[:0], path, "avoiding_episodes")
        needle = "no rows"
    elif case == "config a list":
        write_table(pd.DataFrame(AVOIDING_EPISODES), path, "avoiding_episodes", [1, 2])
        needle = "corrupt slfm metadata"
    else:
        table = pa.Table.from_pandas(pd.DataFrame(AVOIDING_EPISODES), preserve_index=False)
        pq.write_table(table.replace_schema_metadata({b"slfm": b'"avoiding_episodes"'}), path)
        needle = "corrupt slfm metadata"
    before = sorted(p.name for p in results.iterdir())
    single_error(CliRunner().invoke(app, ["report", str(results)]), path.name, needle)
    assert sorted(p.name for p in results.iterdir()) == before
