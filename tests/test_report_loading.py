"""`slfm report` refuses what it would otherwise pool, drop or coerce: duplicated rows and tables,
tables that lost their slfm metadata, wrong dtypes, per-step tables of another deployment, and
tables of one report row trained with different settings."""

import json
import os
import shutil

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.tables import META_DIGEST, ROWS_DIGEST, read_table, write_table

runner = CliRunner()
CONFIG = {"task": "avoiding", "method": "fm", "seed": 0, "data": {"execute_steps": 4},
          "model": {"depth": 3}, "loss": {}, "train": {"epochs": 10}}


def episodes(seed: int, n: int = 16) -> pd.DataFrame:
    return pd.DataFrame({"method": "fm", "seed": seed, "eval_seed": seed, "backend": "pointmass",
                         "l3_radius": 0.025, "episode": np.arange(n), "success": np.arange(n) % 8 == 0,
                         "collision": False, "steps": 80, "route": ["000"] * n})


def steps(seed: int, n: int = 16) -> pd.DataFrame:
    return pd.DataFrame({"method": "fm", "seed": seed, "eval_seed": seed, "episode": np.repeat(np.arange(n), 2),
                         "step": np.tile([0, 1], n).astype(np.int16), "x": 0.5, "y": np.tile([-0.3, -0.2], n)})


def pairs(seed: int) -> pd.DataFrame:
    n = 12
    return pd.DataFrame({"method": "fm", "seed": seed, "backend": "pointmass", "l3_radius": 0.025,
                         "state_id": np.arange(n), "decision_step": 0, "intervention": "noise_resample",
                         "handle_a": -1, "handle_b": -1, "route_a": "000", "route_b": ["012", "000"] * (n // 2),
                         "success_a": True, "success_b": True, "future_sep_m": 0.1})


def deployment(d, seed: int, config=None, extra=None, n: int = 16):
    """What `slfm deploy` writes for one seed: episodes and steps tables with the same stamp."""
    config = {**CONFIG, "seed": seed} if config is None else config
    extra = {"checkpoint": f"runs/fm-s{seed}", "eval_seed": seed, "timing": {"total_s": 1.0 + seed},
             "backend": "pointmass", "l3_radius": 0.025} if extra is None else extra
    write_table(episodes(seed, n), d / f"avoiding_episodes-fm-s{seed}.parquet", "avoiding_episodes", config, extra)
    write_table(steps(seed, n), d / f"avoiding_steps-fm-s{seed}.parquet", "avoiding_steps", config, extra)


@pytest.fixture
def results(tmp_path):
    d = tmp_path / "results"
    for seed in (0, 1):
        deployment(d, seed)
        write_table(pairs(seed), d / f"avoiding_interventions-fm-s{seed}.parquet", "avoiding_interventions",
                    {**CONFIG, "seed": seed}, {"intervene": {"window": 5, "seed": seed}})
    return d


def report(*dirs, out=None):
    return runner.invoke(app, ["report", *map(str, dirs), "--out", str(out or dirs[0])])


def test_clean_folder_reports_two_seeds(results):
    result = report(results)
    assert result.exit_code == 0, result.output
    assert "| FM | 2 x 16 | 0.125 ± 0.000 |" in result.output
    pairs_row = next(line for line in result.output.splitlines() if "| noise_resample |" in line)
    assert "| 2 | 24 | 24 | 0 | — | 24 |" in pairs_row  # seeds, episodes, states, ..., pairs


def _copy_under_other_name(d, tmp_path):
    shutil.copy(d / "avoiding_episodes-fm-s0.parquet", d / "avoiding_episodes-fm-s0-copy.parquet")
    return "avoiding_episodes-fm-s0-copy.parquet"


def _copy_in_second_folder(d, tmp_path):
    other = tmp_path / "more"
    other.mkdir()
    shutil.copy(d / "avoiding_episodes-fm-s1.parquet", other / "avoiding_episodes-fm-s1.parquet")
    return str(other)


def _symlink(d, tmp_path):
    other = tmp_path / "more"
    other.mkdir()
    os.symlink(d / "avoiding_episodes-fm-s0.parquet", other / "avoiding_episodes-fm-s0.parquet")
    return str(other)


def _copied_interventions(d, tmp_path):
    shutil.copy(d / "avoiding_interventions-fm-s0.parquet", d / "avoiding_interventions-fm-s0-again.parquet")
    return "avoiding_interventions-fm-s0"


def _rows_twice(d, tmp_path):
    path = d / "avoiding_episodes-fm-s1.parquet"
    df, meta = read_table(path)
    write_table(pd.concat([df, df.head(3)], ignore_index=True), path, "avoiding_episodes", meta["config"],
                {k: v for k, v in meta.items() if k not in ("kind", "config")})
    return "more than once"


DUPLICATES = {"copy under another name": _copy_under_other_name, "copy in a second folder": _copy_in_second_folder,
              "symlink": _symlink, "copied intervention table": _copied_interventions,
              "rows twice in a table": _rows_twice}


@pytest.mark.parametrize("plant", DUPLICATES.values(), ids=DUPLICATES.keys())
def test_a_row_counted_twice_is_refused(results, tmp_path, plant):
    needle = plant(results, tmp_path)
    dirs = [results] + ([tmp_path / "more"] if (tmp_path / "more").exists() else [])
    line = single_error(report(*dirs), needle)
    assert "episode=" in line or "state_id=" in line


def test_a_folder_named_twice_is_read_once(results, tmp_path):
    link = tmp_path / "again"
    os.symlink(results, link)
    result = report(results, results, link)
    assert result.exit_code == 0, result.output
    assert "| FM | 2 x 16 |" in result.output


def test_single_tables_report_the_seeds_they_name(results, tmp_path):
    """Tables named one by one report those seeds alone; a table named beside its folder is read once."""
    chosen = [results / f"avoiding_{kind}-fm-s1.parquet" for kind in ("episodes", "steps", "interventions")]
    result = report(*chosen, out=tmp_path / "one-seed")
    assert result.exit_code == 0, result.output
    assert "| FM | 1 x 16 |" in result.output
    both = report(results, chosen[0], out=tmp_path / "again")
    assert both.exit_code == 0, both.output
    assert "| FM | 2 x 16 |" in both.output
    s0 = [results / f"avoiding_{kind}-fm-s0.parquet" for kind in ("episodes", "steps")]
    assert "subfolder" not in report(*s0, out=tmp_path / "s0").output


def test_a_table_first_without_out_is_refused(results):
    result = runner.invoke(app, ["report", str(results / "avoiding_episodes-fm-s0.parquet")])
    single_error(result, "is a table; name the report folder with --out")


def _plain_parquet(path):
    read_table(path)[0].to_parquet(path)  # rewritten outside slfm: the metadata is gone


def _other_kind(path):
    df, meta = read_table(path)
    write_table(df, path, "avoiding_something", meta["config"])


@pytest.mark.parametrize("damage", [_plain_parquet, _other_kind], ids=["no metadata", "kind edited"])
def test_a_table_named_as_ours_without_its_kind_is_refused(results, damage):
    damage(results / "avoiding_episodes-fm-s1.parquet")
    single_error(report(results), "avoiding_episodes-fm-s1.parquet", "avoiding_episodes")


def _nan_success(df):
    return df.assign(success=np.where(df.episode == 1, np.nan, df.success.astype(float)))


def _yes_no(df):
    return df.assign(success=np.where(df.success, "yes", "no"))


def _int_routes(df):
    return df.assign(route=7)


def _float_episode(df):
    return df.assign(episode=df.episode.astype(float))


def _missing_route(df):
    return df.assign(route=[None] + ["000"] * (len(df) - 1))


COERCED = {"NaN success": (_nan_success, "success"), "yes/no success": (_yes_no, "success"),
           "int routes": (_int_routes, "route"), "float episode ids": (_float_episode, "episode"),
           "missing route": (_missing_route, "route")}


@pytest.mark.parametrize(("edit", "column"), COERCED.values(), ids=COERCED.keys())
def test_values_of_the_wrong_dtype_are_refused(results, edit, column):
    path = results / "avoiding_episodes-fm-s0.parquet"
    df, meta = read_table(path)
    write_table(edit(df), path, "avoiding_episodes", meta["config"],
                {k: v for k, v in meta.items() if k not in ("kind", "config")})
    single_error(report(results), "avoiding_episodes-fm-s0.parquet", f"column {column}")


def test_steps_of_an_older_deployment_are_refused(results):
    # a newer deploy of seed 0 was killed after its episodes table: the old steps table is still there
    path = results / "avoiding_episodes-fm-s0.parquet"
    config = {**CONFIG, "seed": 0}
    write_table(episodes(0, 8), path, "avoiding_episodes", config,
                {"checkpoint": "runs/fm-s0", "eval_seed": 0, "timing": {"total_s": 9.0}, "backend": "pointmass",
                 "l3_radius": 0.025})
    single_error(report(results), "avoiding_steps-fm-s0.parquet", "avoiding_episodes-fm-s0.parquet",
                 "another deployment")


def test_steps_without_their_episodes_are_refused(results):
    (results / "avoiding_episodes-fm-s1.parquet").unlink()
    single_error(report(results), "avoiding_steps-fm-s1.parquet", "no episodes table")


def _custom(seed: int, width: int) -> dict:
    many = {"depth": 1, "head_depth": 2, "n_steps": 3, "time_features": 2, "width": width}  # far from any preset
    return {**CONFIG, "seed": seed, "model": many}


def test_two_custom_configs_never_share_a_row(tmp_path):
    d = tmp_path / "results"
    deployment(d, 0, config=_custom(0, 32))
    deployment(d, 1, config=_custom(1, 64))
    result = report(d)
    assert result.exit_code == 0, result.output
    assert "| FM | 2 x 16 |" not in result.output
    assert result.output.count("| FM | 1 x 16 |") == 2
    assert result.output.count("preset `custom ") == 2


def test_tables_of_one_row_with_other_settings_are_refused(tmp_path):
    d = tmp_path / "results"
    deployment(d, 0)
    deployment(d, 1, config={**CONFIG, "seed": 1, "data": {"execute_steps": 4, "n_demos": 12}})
    single_error(report(d), "avoiding_episodes-fm-s0.parquet", "avoiding_episodes-fm-s1.parquet",
                 "data.n_demos", "different settings")


# --- the rows a table was written with, checked on read; what the report did not read, named ---------

def _edit_rows(path, edit):
    table = pq.read_table(path)
    df = edit(table.to_pandas())
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(table.schema.metadata),
                   path)  # the slfm metadata kept, digest included


def test_rows_edited_after_writing_are_refused(results):
    path = results / "avoiding_episodes-fm-s0.parquet"
    _edit_rows(path, lambda df: df.assign(success=True))
    single_error(report(results), str(path), "rows do not match their recorded digest (edited?)")


def test_metadata_edited_after_writing_is_refused(results):
    path = results / "avoiding_episodes-fm-s0.parquet"
    df, meta = read_table(path)
    meta["config"]["train"]["epochs"] = 1000  # a forged recipe over the same rows
    table = pa.Table.from_pandas(df, preserve_index=False)
    pq.write_table(table.replace_schema_metadata({b"slfm": json.dumps(meta).encode()}), path)
    single_error(report(results), str(path), "slfm metadata does not match its recorded digest (edited?)")


def test_a_table_without_a_recorded_digest_is_read_as_before(results):
    path = results / "avoiding_episodes-fm-s0.parquet"
    df, meta = read_table(path)
    table = pa.Table.from_pandas(df, preserve_index=False)
    older = {k: v for k, v in meta.items() if k not in (ROWS_DIGEST, META_DIGEST)}  # as tables before digests
    pq.write_table(table.replace_schema_metadata({b"slfm": json.dumps(older).encode()}), path)
    result = report(results)
    assert result.exit_code == 0, result.output
    assert "| FM | 2 x 16 | 0.125 ± 0.000 |" in result.output


def test_the_report_names_the_parquet_files_it_did_not_read(results):
    sub = results / "seed2"
    deployment(sub, 2)
    pd.DataFrame({"a": [1]}).to_parquet(results / "notes.parquet")
    (results / ".intervene-t").mkdir()  # slfm's own hidden folders (parts, pending writes) are not listed
    shutil.copy(results / "avoiding_episodes-fm-s0.parquet", results / ".intervene-t" / "part-0000.parquet")
    assert report(results).exit_code == 0
    lines = [line for line in (results / "report.md").read_text().splitlines() if line.startswith("**Not read:**")]
    assert lines == ["**Not read:** `notes.parquet` (not an slfm table); `seed2/` (a subfolder holding 2 Parquet "
                     "files; name it to report it)."]
    assert report(results, sub, out=results).exit_code == 0
    assert "`seed2/`" not in (results / "report.md").read_text()


# --- videos: shown only while the tables they were rendered from are the folder's --------------------

def _video(folder, name, sources):
    """What `slfm render` leaves for one clip (stand-in bytes: the report only links them) and its record."""
    from protocols.render import record_sources

    videos = folder / "videos"
    videos.mkdir(exist_ok=True)
    files = {"mp4": videos / f"{name}.mp4", "poster": videos / f"{name}.png"}
    for path in files.values():
        path.write_bytes(b"frames")
    record_sources([files], sources)


def _videos_part(text):
    return text.split("## Videos", 1)[1].split("\n## ", 1)[0] if "## Videos" in text else ""


def test_videos_of_a_redeployed_table_are_not_shown_and_control_clips_are_labelled(results):
    ep, st = results / "avoiding_episodes-fm-s0.parquet", results / "avoiding_steps-fm-s0.parquet"
    _video(results, "episode-fm-s0-e1", [ep, st])
    _video(results, "control-fm-s0-012", [results / "avoiding_interventions-fm-s0.parquet"])
    assert not list((results / "videos").glob(".*"))  # records written atomically, no temporary left
    assert report(results).exit_code == 0
    shown = _videos_part((results / "report.md").read_text())
    assert "**episode-fm-s0-e1** (free episode)" in shown and "**control-fm-s0-012** (route control)" in shown
    deployment(results, 0, n=12)  # redeployed: the clip's episode table is another one now
    assert report(results).exit_code == 0
    shown = _videos_part((results / "report.md").read_text())
    assert "**episode-fm-s0-e1**" not in shown and "**control-fm-s0-012**" in shown
    assert "Not shown: 1 video(s) rendered from tables that are no longer the ones in these folders" in shown


def test_a_video_without_a_record_is_shown_as_before_and_a_link_loop_is_named(results):
    videos = results / "videos"
    videos.mkdir()
    (videos / "episode-fm-s1-e0.mp4").write_bytes(b"frames")  # rendered before records were written
    os.symlink(videos / "loop.mp4", videos / "loop.mp4")
    result = report(results)
    assert result.exit_code == 0, result.output
    shown = _videos_part((results / "report.md").read_text())
    assert "**episode-fm-s1-e0** (free episode)" in shown and "Not shown: `loop.mp4` (not a regular file)" in shown


# --- inputs that raised a traceback ----------------------------------------------------------------

def test_episodes_tables_with_and_without_handles_are_one_error(results):
    with_handles = episodes(2).assign(handles=[np.zeros(20, dtype=np.int16)] * 16)
    write_table(with_handles, results / "avoiding_episodes-fm-s2.parquet", "avoiding_episodes", {**CONFIG, "seed": 2},
                {"checkpoint": "runs/fm-s2", "eval_seed": 2, "backend": "pointmass", "l3_radius": 0.025})
    single_error(report(results), "avoiding_episodes-fm-s0.parquet", "lacks the 'handles' column")


def test_a_symlink_loop_of_tables_is_one_error_naming_it(results):
    os.symlink(results / "b.parquet", results / "a.parquet")
    os.symlink(results / "a.parquet", results / "b.parquet")
    single_error(report(results), "a.parquet", "a symlink loop")


def test_a_report_over_more_tables_than_it_reads_in_reasonable_time_is_refused_up_front(tmp_path, monkeypatch):
    from slfm_cli.report import loading

    monkeypatch.setattr(loading, "MAX_TABLES", 20)  # stands for 2000: the rule, not the files, is tested
    monkeypatch.setattr(loading, "read_table", lambda *a, **k: pytest.fail("a table was read"))
    d = tmp_path / "many"
    d.mkdir()
    for seed in range(21):
        pd.DataFrame({"a": [1, 2]}).to_parquet(d / f"t{seed}.parquet")
    single_error(report(d), "21 Parquet files", "limit of 20", "fewer folders")
