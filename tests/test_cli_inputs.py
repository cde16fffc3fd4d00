"""Inputs the CLI refuses: numeric config values out of any sane range, models too large to train,
unusable paths (over-long components, non-UTF-8 names, a folder where an output file goes), a full disk
while writing, and sweep/control options refused only late or not at all. Each is one `error:` line,
before any work where the input says so, and leaves no half-written file."""

from __future__ import annotations

import errno
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import checkpoint, config
from slfm_cli.core.data import Normalizer
from slfm_cli.core.methods import BUILTIN_METHODS, build_policy, method_class
from tasks.crossing import CrossingTask

runner = CliRunner()
TINY_SETS = ["--set", "model.width=16", "--set", "model.depth=1", "--set", "data.n_samples=128",
             "--set", "train.batch_size=64", "--no-progress"]
TINY_CROSSING = [*TINY_SETS, "--epochs", "1"]
LONG = "a" * 300  # one path component past NAME_MAX (255 bytes)
NOT_UTF8 = os.fsdecode(b"r\xff")  # how Python hands a non-UTF-8 file name from argv: a lone surrogate


def build(method="slfm", **kw):
    return config.build("crossing", method, 0, {}, **kw)


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def leftovers(folder: Path) -> list[str]:
    """Temporary siblings the atomic writers leave when they fail to clean up."""
    return [p.name for p in folder.rglob("*") if p.name.endswith(".tmp")] if folder.exists() else []


@pytest.fixture(scope="module")
def crossing_ck(tmp_path_factory):
    root = tmp_path_factory.mktemp("crossing")
    cfg = config.build("crossing", "slfm", 0, CrossingTask().defaults(), overrides={"model": {"width": 16,
                                                                                             "depth": 1}})
    policy = build_policy(cfg, 1, 2)
    checkpoint.save(root, policy, cfg, Normalizer(np.zeros(1), np.ones(1)), Normalizer(np.zeros(2), np.ones(2)),
                    epoch=1)
    return root


@pytest.fixture
def captured(monkeypatch):
    """`slfm train` up to the training loop: the config it would train."""
    seen = {}

    def fake_train(cfg, dataset, out, resume=False, progress=True):
        seen.update(cfg=cfg)
        return SimpleNamespace(epochs=cfg.train.epochs, seconds=0.0)

    monkeypatch.setattr("slfm_cli.core.train.train", fake_train)
    return seen


@pytest.fixture
def no_sweep(monkeypatch):
    monkeypatch.setattr("slfm_cli.sweep.sweep", lambda *a, **k: pytest.fail("the sweep ran"))


# --- numeric config values: finite and in a sane range, up front -------------------------------------

@pytest.mark.parametrize("item", ["train.lr=1e300", "train.lr=2.0", "train.weight_decay=1e300", "loss.beta=1e300",
                                  "model.lift_scale=1e300", "model.sigma_min=1e300", "train.grad_clip=1e300",
                                  "train.epochs=1000000000000", "train.batch_size=1000000000000",
                                  "train.checkpoint_every=1000000000000"])
def test_train_refuses_a_numeric_value_out_of_range(captured, tmp_path, item):
    single_error(invoke("train", "--out", tmp_path / "run", *TINY_SETS, "--set", item), item.split("=")[0])
    assert not captured


def test_fixed_means_out_of_range_are_refused():
    with pytest.raises(config.ConfigError, match="fixed_means"):
        build(overrides={"model": {"fixed_means": [[0.0, 1e300], [1.0, 2.0]]}})


# --- a model too large to train here: refused from the config, with the estimate and the limit -------

def test_a_model_whose_weights_and_adam_state_exceed_the_memory_limit_is_refused_from_its_config():
    cfg = build(overrides={"model": {"width": 8192, "depth": 64, "head_depth": 64}})  # inside the size bounds
    with pytest.raises(config.ConfigError) as err:
        config.check_training_memory(cfg, weight_bound(cfg))
    # 195 width x width matrices x 16 bytes (weights, gradients, AdamW's two moments)
    assert "195.0 GiB" in str(err.value) and "limit" in str(err.value) and "\n" not in str(err.value)


def test_train_refuses_the_battery_model_with_one_line_before_building_it(tmp_path, monkeypatch):
    monkeypatch.setattr(config, "physical_memory", lambda: 24 * 2**30)  # the CI machines' 24 GiB
    result = runner.invoke(app, ["train", "--out", str(tmp_path / "run"), "--set", "model.width=8192", "--set",
                                 "model.depth=64", "--set", "model.head_depth=64", "--epochs", "1"])
    single_error(result, "195.0 GiB")
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_the_memory_limit_is_a_fraction_of_physical_memory(monkeypatch):
    monkeypatch.setattr(config, "physical_memory", lambda: 2**30)
    small = build(overrides={"model": {"width": 1024, "depth": 6, "head_depth": 2}})  # 272 MB
    config.check_training_memory(small, weight_bound(small))
    large = build(overrides={"model": {"width": 2048, "depth": 6, "head_depth": 2}})  # 1.1 GB
    with pytest.raises(config.ConfigError, match=r"limit of 0\.5 GiB \(50% of this machine's 1\.0 GiB\)"):
        config.check_training_memory(large, weight_bound(large))
    monkeypatch.setattr(config, "physical_memory", lambda: None)  # a system that does not say: no check
    config.check_training_memory(large, weight_bound(large))


def weight_bound(cfg) -> int:
    return method_class(cfg.method).weight_lower_bound(cfg)


@pytest.mark.parametrize("method", BUILTIN_METHODS)
def test_the_weight_estimate_is_a_lower_bound_of_every_policy(method):
    cfg = build(method, overrides={"model": {"width": 512, "depth": 3, "head_depth": 2}})
    with torch.device("meta"):
        policy = build_policy(cfg, 1, 1)
    actual = sum(p.numel() for p in policy.parameters())
    assert 0.9 * actual <= weight_bound(cfg) <= actual


# --- paths: checked (UTF-8, components <= 255 bytes, no folder at a target) before any work ---------

PATH_CASES = {
    "deploy --out": (lambda t, ck: ["deploy", "--checkpoint", ck, "--out", t / LONG], "--out"),
    "deploy --checkpoint": (lambda t, ck: ["deploy", "--checkpoint", t / LONG, "--out", t / "o"], "--checkpoint"),
    "train --out": (lambda t, ck: ["train", "--out", t / LONG, *TINY_CROSSING], "--out"),
    "train --data": (lambda t, ck: ["train", "--out", t / "o", "--data", t / LONG, *TINY_CROSSING], "--data"),
    "train --config": (lambda t, ck: ["train", "--out", t / "o", "--config", t / LONG / "c.toml"], "--config"),
    "report folder": (lambda t, ck: ["report", t / LONG], "DIRS"),
    "report --out": (lambda t, ck: ["report", t, "--out", t / LONG], "--out"),
    "replay --setpoints": (lambda t, ck: ["replay", "--out", t / "o", "--setpoints", t / f"{LONG}.parquet",
                                          "--backend", "pointmass"], "--setpoints"),
    "intervene --checkpoint": (lambda t, ck: ["intervene", "--checkpoint", t / LONG, "--out", t / "o"],
                               "--checkpoint"),
    "sweep --runs": (lambda t, ck: ["sweep", "--runs", t / LONG, "--results", t / "o"], "--runs"),
}


@pytest.mark.parametrize("case", PATH_CASES)
def test_a_path_component_over_255_bytes_is_one_error_line(crossing_ck, captured, no_sweep, tmp_path, case):
    make, option = PATH_CASES[case]
    line = single_error(invoke(*make(tmp_path, crossing_ck)), option, "bytes (at most 255)")
    assert LONG not in line  # shortened, not the whole component
    assert not captured and not (tmp_path / "o").exists()


def test_report_on_a_non_utf8_folder_name_is_one_error_line(tmp_path):
    folder = tmp_path / NOT_UTF8
    os.mkdir(os.fsencode(folder))
    single_error(invoke("report", folder), "not valid UTF-8", "r\\xff")
    assert not (folder / "report.md").exists()


def test_deploy_to_a_non_utf8_out_is_refused_before_the_work(crossing_ck, tmp_path, monkeypatch):
    monkeypatch.setattr("tasks.crossing.sample_crossing", lambda *a: pytest.fail("the work ran"))
    single_error(invoke("deploy", "--checkpoint", crossing_ck, "--out", tmp_path / NOT_UTF8), "--out",
                 "not valid UTF-8")
    assert os.listdir(tmp_path) == []


def test_deploy_refuses_a_folder_where_its_table_goes_before_the_work(crossing_ck, tmp_path, monkeypatch):
    monkeypatch.setattr("tasks.crossing.sample_crossing", lambda *a: pytest.fail("the work ran"))
    (tmp_path / "crossing_samples-slfm-s0.parquet").mkdir()
    single_error(invoke("deploy", "--checkpoint", crossing_ck, "--out", tmp_path), "--out",
                 "crossing_samples-slfm-s0.parquet", "folder")


def test_report_refuses_a_folder_named_report_md(crossing_ck, tmp_path):
    results = tmp_path / "results"
    assert invoke("deploy", "--checkpoint", crossing_ck, "--out", results, "--samples", 10).exit_code == 0
    (tmp_path / "rep" / "report.md").mkdir(parents=True)
    single_error(invoke("report", results, "--out", tmp_path / "rep"), "report.md", "folder")


# --- a full disk while writing: one line naming the folder; no half-written file ----------------------

@pytest.fixture
def full_disk(monkeypatch):
    """Parquet writes fail as on a full device, after writing part of the file."""
    def write_table(table, where, **kw):
        Path(where).write_bytes(b"PAR1 half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("slfm_cli.core.tables.pq.write_table", write_table)


def test_deploy_on_a_full_disk_is_one_error_line(crossing_ck, tmp_path, full_disk):
    out = tmp_path / "results"
    single_error(invoke("deploy", "--checkpoint", crossing_ck, "--out", out, "--samples", 10),
                 "no space left", str(out), "free")
    assert os.listdir(out) == []


def test_intervene_on_a_full_disk_is_one_error_line(tmp_path, full_disk):
    from tasks.avoiding_task import AvoidingTask

    task = AvoidingTask()
    cfg = config.build("avoiding", "slfm", 0, task.defaults(), overrides={
        "model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
        "data": {"source": "scripted", "n_demos": 4}, "env": {"backend": "pointmass"}})
    policy = build_policy(cfg, 12, 8)
    ck = tmp_path / "ck"
    checkpoint.save(ck, policy, cfg, Normalizer(np.zeros(12), np.ones(12)), Normalizer(np.zeros(8), np.ones(8)),
                    epoch=1)
    out = tmp_path / "results"
    single_error(invoke("intervene", "--checkpoint", ck, "--out", out, "--no-progress", "--states", 1,
                        "--candidates", 1, "--chunk", 1, "--window", 1, "--entropy-threshold", 0),
                 "no space left", str(out))
    assert not leftovers(out) and not list(out.glob("*.parquet"))


def test_report_on_a_full_disk_is_one_error_line(crossing_ck, tmp_path, monkeypatch):
    results = tmp_path / "results"
    assert invoke("deploy", "--checkpoint", crossing_ck, "--out", results, "--samples", 10).exit_code == 0
    real = Path.write_text

    def write_text(self, text, *args, **kw):
        real(self, text[:10], *args, **kw)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", write_text)
    single_error(invoke("report", results), "no space left", str(results))
    assert not (results / "report.md").exists() and not leftovers(results)


def test_train_on_a_full_disk_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    real, calls = torch.save, []

    def save(obj, where, *args, **kw):
        calls.append(where)
        if len(calls) == 2:  # the second checkpoint's optimizer state meets the full device
            Path(where).write_bytes(b"PK half")
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 760576 vs 760464")
        return real(obj, where, *args, **kw)

    monkeypatch.setattr(torch, "save", save)
    out = tmp_path / "run"
    single_error(invoke("train", "--out", out, *TINY_CROSSING, "--epochs", 3, "--set", "train.checkpoint_every=1"),
                 "no space left", str(out), "a checkpoint takes about")
    assert checkpoint.load(out).epoch == 1  # the last complete checkpoint
    assert not (out / checkpoint.PENDING_DIR).exists() and not leftovers(out)


# --- sweep: every option it forwards checked before the first job ------------------------------------

@pytest.mark.parametrize("args,needles", [
    (["--seeds", ""], ["--seeds", "empty"]),
    (["--seeds", " , "], ["--seeds", "empty"]),
    (["--intervene-entropy-threshold", 5], ["--intervene-entropy-threshold"]),
    (["--intervene-entropy-threshold", "nan"], ["--intervene-entropy-threshold"]),
    (["--intervene-states", 10**6], ["--intervene-states"]),
    (["--task", "pusht", "--intervene-entropy-threshold", 1.3], ["--intervene-entropy-threshold"]),
    (["--task", "pusht", "--intervene-depths", "-0.1"], ["--intervene-depths", "pusht"]),
    (["--task", "pusht", "--intervene-window", 301], ["--intervene-window", "300"]),
    (["--set", "train.lr=1e300"], ["train.lr"]),
    (["--set", "model.width=8192", "--set", "model.depth=64"], ["GiB", "limit"]),
    (["--preset", "gpu"], ["preset"]),
])
def test_sweep_refuses_bad_options_before_any_job(no_sweep, tmp_path, args, needles):
    single_error(invoke("sweep", "--runs", tmp_path / "r", "--results", tmp_path / "s", *args), *needles)
    assert not (tmp_path / "r").exists()


# --- control: what the help says, enforced ----------------------------------------------------------

@pytest.mark.parametrize("args,needles", [
    (["--test-episodes", "1000-1010"], ["--test-episodes", "32", "(11)"]),
    (["--fit-episodes", "2000-1000000000"], ["--fit-episodes", "1 to 100000 episodes"]),
    (["--fit-episodes", f"0-{2**63}"], ["--fit-episodes", "2**63-1"]),
])
def test_control_range_options(tmp_path, args, needles):
    single_error(invoke("control", "--checkpoint", tmp_path / "none", "--out", tmp_path / "o", *args), *needles)
    assert not (tmp_path / "o").exists()


# --- render: tables and folders it cannot use, each one error line before any frame -----------------

@pytest.fixture(scope="module")
def av_run(tmp_path_factory):
    """A tiny point-mass SL-FM run, deployed (2 episodes) and intervened on (2 states)."""
    from tiny import train_avoiding

    root = tmp_path_factory.mktemp("render")
    run = train_avoiding(root, ("slfm",))["slfm"]
    tables = root / "tables"
    assert invoke("deploy", "--checkpoint", run, "--out", tables, "--episodes", 2, "--no-progress").exit_code == 0
    result = invoke("intervene", "--checkpoint", run, "--out", tables, "--states", 2, "--entropy-threshold", 0,
                    "--no-progress")
    assert result.exit_code == 0, result.output
    return run, tables


def rewritten(path: Path, target: Path, edit) -> Path:
    """The table at path with its rows edited, written as slfm writes it (so its digest matches) to target."""
    from slfm_cli.core.tables import ROWS_DIGEST, read_table, write_table

    df, meta = read_table(path)
    write_table(edit(df), target, meta["kind"], meta["config"],
                {k: v for k, v in meta.items() if k not in ("kind", "config", ROWS_DIGEST)})
    return target


def control_table(av_run, tmp_path, schedule: str) -> Path:
    """A route-control table of the run whose one reached target has `schedule`."""
    from slfm_cli.core.tables import write_table
    from tasks.registry import load_checkpoint

    run, _ = av_run
    df = pd.DataFrame({"method": "slfm", "seed": 0, "target": ["012"], "search": "exhaustive", "slots": 1,
                       "every": 5, "fit_episodes": 2, "fit_success": 1.0, "test_success": 1.0, "free_success": 0.5,
                       "schedule": schedule, "path_episode": 1000, "path": [[0.5, -0.28]], "backend": "pointmass",
                       "l3_radius": 0.025})
    return write_table(df, tmp_path / "avoiding_control-slfm-s0-t.parquet", "avoiding_control",
                       load_checkpoint(run).cfg.to_dict(),
                       {"control": {"every": 5, "seed": 0, "search": "exhaustive"}, "ppo": None})


def render(table, *extra):
    return invoke("render", table, "--no-progress", *extra)


def test_render_refuses_a_folder_where_its_gif_goes(av_run, tmp_path):
    _, tables = av_run
    (tmp_path / "episode-slfm-s0-e0.gif").mkdir()
    single_error(render(tables / "avoiding_steps-slfm-s0.parquet", "--out", tmp_path), "--out",
                 "episode-slfm-s0-e0.gif", "folder")


@pytest.mark.parametrize("schedule", ["9", "1x"])
def test_render_of_a_control_schedule_the_checkpoint_cannot_follow_is_one_error(av_run, tmp_path, schedule):
    run, _ = av_run
    single_error(render(control_table(av_run, tmp_path, schedule), "--checkpoint", run, "--out", tmp_path / "v"),
                 "target 012", f"schedule '{schedule}'", "handles")


def test_render_of_a_target_that_is_not_a_route_says_so(av_run, tmp_path):
    run, _ = av_run
    line = single_error(render(control_table(av_run, tmp_path, "1"), "--checkpoint", run, "--targets", "999",
                               "--out", tmp_path / "v"), "999", "not a route")
    assert "not reached" not in line


def test_render_of_branches_of_a_handle_the_checkpoint_lacks_is_one_error(av_run, tmp_path):
    run, tables = av_run
    table = rewritten(next(tables.glob("avoiding_interventions-*.parquet")),
                      tmp_path / "avoiding_interventions-slfm-s0.parquet", lambda df: df.assign(handle_a=77))
    single_error(render(table, "--checkpoint", run, "--out", tmp_path / "v"), "handle_a 77", "not a branch")


# --- errors that named the wrong thing ----------------------------------------------------------------

def test_render_of_a_steps_table_holding_nan_blames_the_table(av_run, tmp_path):
    _, tables = av_run
    rewritten(tables / "avoiding_episodes-slfm-s0.parquet", tmp_path / "avoiding_episodes-slfm-s0.parquet",
              lambda df: df)
    steps = rewritten(tables / "avoiding_steps-slfm-s0.parquet", tmp_path / "avoiding_steps-slfm-s0.parquet",
                      lambda df: df.assign(des_x=np.where(df.step == 3, np.nan, df.des_x)))
    line = single_error(render(steps, "--out", tmp_path / "v"), "steps table holds a non-finite des_x",
                        "episode 0, step 3")
    assert "policy" not in line


def test_render_on_a_full_disk_names_the_video_folder(av_run, tmp_path, monkeypatch):
    def full(*args, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("protocols.render.render_episodes", full)
    _, tables = av_run
    line = single_error(render(tables / "avoiding_steps-slfm-s0.parquet"), "no space left",
                        str(tables / "videos"))
    assert "device of . " not in line


def test_deploy_video_onto_a_folder_where_the_mp4_goes_says_the_tables_were_written(av_run, tmp_path):
    run, _ = av_run
    (tmp_path / "videos" / "episode-slfm-s0-e0.mp4").mkdir(parents=True)
    line = single_error(invoke("deploy", "--checkpoint", run, "--out", tmp_path, "--episodes", 2, "--video", 1,
                               "--no-progress"), "the tables are written, the video is not",
                        "episode-slfm-s0-e0.mp4")
    assert "--out" not in line
    assert (tmp_path / "avoiding_episodes-slfm-s0.parquet").is_file()


def test_deploy_of_a_simulated_task_on_a_full_disk_is_one_error_line(av_run, tmp_path, full_disk):
    run, _ = av_run
    single_error(invoke("deploy", "--checkpoint", run, "--out", tmp_path / "o", "--episodes", 2, "--no-progress"),
                 "No space left on device", str(tmp_path / "o"))


# --- memory and time: bounded up front, one line stating the limit and how to split the work ------------

def test_a_control_search_of_too_many_rollout_steps_is_refused_before_any_rollout(av_run, tmp_path, monkeypatch):
    monkeypatch.setattr("protocols.control.rollout_schedules", lambda *a, **k: pytest.fail("a rollout ran"))
    run, _ = av_run
    single_error(invoke("control", "--checkpoint", run, "--out", tmp_path / "o", "--slots", 6, "--every", 1,
                        "--fit-episodes", "0-999"), "4^6 schedules on 1000 fit episodes", "limit",
                 "fewer --fit-episodes")


def test_intervene_refuses_more_candidates_than_one_batch_holds(av_run, tmp_path, monkeypatch):
    monkeypatch.setattr("protocols.intervene.intervene", lambda *a, **k: pytest.fail("the search ran"))
    run, _ = av_run
    single_error(invoke("intervene", "--checkpoint", run, "--out", tmp_path / "o", "--candidates", 1_000_000),
                 "--candidates", "1000000", "limit of 100000", "another --seed")
    single_error(invoke("intervene", "--checkpoint", run, "--out", tmp_path / "o", "--states", 100_000),
                 "400000", "4 per --states")


def test_a_crossing_paths_table_of_100000_steps_is_refused_before_drawing(crossing_ck, tmp_path):
    out = tmp_path / "res"
    assert invoke("deploy", "--checkpoint", crossing_ck, "--out", out, "--samples", 8).exit_code == 0
    paths = next(out.glob("crossing_paths-*.parquet"))
    rewritten(paths, paths, lambda df: df.assign(step=np.where(df.index == 0, 100_000, df.step)))
    single_error(invoke("render", next(out.glob("crossing_samples-*.parquet")), "--no-progress"),
                 "100000 Euler steps", "500005 frames", "limit of 10000")


def test_videos_stream_their_frames_and_bound_what_the_gif_holds(tmp_path):
    from protocols import video

    frames = [np.full((64, 96, 3), 20 * i, dtype=np.uint8) for i in range(5)]
    with video.VideoWriter(tmp_path / "a.mp4", 10, len(frames), tmp_path / "a.gif") as writer:
        for frame in frames:
            writer.append(frame)
        assert len(writer.picked) == 3 and writer.picked[0].size == (48, 32)  # GIF frames only, at half size
    assert len(video.read_mp4(tmp_path / "a.mp4")) == 5
    assert (tmp_path / "a.gif").read_bytes() == video.write_gif(frames, tmp_path / "b.gif", 10).read_bytes()
    big = np.zeros((1080 * 2 + 40, 1920 * 2, 3), dtype=np.uint8)  # four 1920x1080 branch panels
    with pytest.raises(config.ConfigError, match=r"limit of 512 MiB: render with --no-gif"):
        with video.VideoWriter(tmp_path / "c.mp4", 10, 250, tmp_path / "c.gif") as writer:
            writer.append(big)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4", "b.gif"]  # nothing half-written
