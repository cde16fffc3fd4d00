"""CLI options: no stale table of a deployment's own tag, explicit options beat a
TOML file, seeds and sizes range-checked up front, output folders checked before the work, bad
checkpoint metadata and unreadable --config files refused with one line."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from cli_errors import single_error
from safetensors.torch import save_file
from typer.testing import CliRunner

from slfm_cli.cli import MAX_EPISODES, app
from slfm_cli.core import checkpoint, config, rng
from slfm_cli.core.data import Normalizer
from slfm_cli.core.methods import build_policy
from tasks.avoiding_task import AvoidingTask
from tasks.crossing import CrossingTask

runner = CliRunner()
BIG_SEED = 2**64
TINY_AVOIDING = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
                 "data": {"source": "scripted", "n_demos": 4}, "env": {"backend": "pointmass"}}
TINY_CROSSING = ["--set", "model.width=16", "--set", "model.depth=1", "--set", "data.n_samples=128",
                 "--set", "train.batch_size=64", "--epochs", "1", "--no-progress"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def ok(result):
    assert result.exit_code == 0, result.output
    return result


def save_untrained(root: Path, task, method: str, overrides: dict, obs_dim: int, act_dim: int) -> Path:
    cfg = config.build(task.name, method, 0, task.defaults(), overrides=overrides)
    policy = build_policy(cfg, obs_dim, act_dim)
    checkpoint.save(root, policy, cfg, Normalizer(np.zeros(obs_dim), np.ones(obs_dim)),
                    Normalizer(np.zeros(act_dim), np.full(act_dim, 0.01)), epoch=1)
    return root


@pytest.fixture(scope="module")
def avoiding_ck(tmp_path_factory):
    return save_untrained(tmp_path_factory.mktemp("avoiding"), AvoidingTask(), "slfm", TINY_AVOIDING, 12, 8)


@pytest.fixture(scope="module")
def crossing_ck(tmp_path_factory):
    return save_untrained(tmp_path_factory.mktemp("crossing"), CrossingTask(), "slfm",
                          {"model": {"width": 16, "depth": 1}}, 1, 2)


@pytest.fixture
def captured(monkeypatch):
    """`slfm train` up to the training loop: the config and data it would train on."""
    seen = {}

    def fake_train(cfg, dataset, out, resume=False, progress=True):
        seen.update(cfg=cfg, dataset=dataset, out=out)
        return SimpleNamespace(epochs=cfg.train.epochs, trained=cfg.train.epochs, seconds=0.0)

    monkeypatch.setattr("slfm_cli.core.train.train", fake_train)
    return seen


# --- 2: deploy --no-trajectories leaves no stale per-step table of its tag ------------------------

def test_deploy_without_trajectories_removes_the_older_steps_table_of_its_tag(avoiding_ck, tmp_path):
    out = tmp_path / "results"
    ok(invoke("deploy", "--checkpoint", avoiding_ck, "--out", out, "--episodes", 2, "--no-progress"))
    ok(invoke("deploy", "--checkpoint", avoiding_ck, "--out", out, "--episodes", 2, "--seed", 5, "--no-progress"))
    assert (out / "avoiding_steps-slfm-s0.parquet").exists() and (out / "avoiding_steps-slfm-s0-e5.parquet").exists()
    ok(invoke("deploy", "--checkpoint", avoiding_ck, "--out", out, "--episodes", 3, "--no-trajectories",
              "--no-progress"))
    assert not (out / "avoiding_steps-slfm-s0.parquet").exists()
    assert len(pd.read_parquet(out / "avoiding_episodes-slfm-s0.parquet")) == 3
    assert (out / "avoiding_steps-slfm-s0-e5.parquet").exists()  # another tag's table is not ours to remove
    # again without trajectories, nothing to remove: fine
    ok(invoke("deploy", "--checkpoint", avoiding_ck, "--out", out, "--episodes", 2, "--no-trajectories",
              "--no-progress"))


def test_stale_steps_table_is_removed_only_after_the_new_episodes_table(avoiding_ck, tmp_path, monkeypatch):
    out = tmp_path / "results"
    ok(invoke("deploy", "--checkpoint", avoiding_ck, "--out", out, "--episodes", 2, "--no-progress"))
    steps = (out / "avoiding_steps-slfm-s0.parquet").read_bytes()

    def broken(*args, **kw):
        raise OSError("disk full")

    monkeypatch.setattr("slfm_cli.core.tables.write_table", broken)
    result = invoke("deploy", "--checkpoint", avoiding_ck, "--out", out, "--episodes", 2, "--no-trajectories",
                    "--no-progress")
    assert result.exit_code != 0
    assert (out / "avoiding_steps-slfm-s0.parquet").read_bytes() == steps  # with the episodes it belongs to


# --- 3: explicit --task/--method/--seed beat a --config TOML -----------------------------------------

@pytest.fixture
def toml(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('task = "avoiding"\nmethod = "fm"\nseed = 5\n'
                    '[model]\nwidth = 16\ndepth = 1\nhead_depth = 0\n[data]\nsource = "scripted"\nn_demos = 2\n')
    return path


def test_explicit_options_beat_the_toml(captured, toml, tmp_path):
    ok(invoke("train", "--config", toml, "--task", "crossing", "--method", "slfm", "--seed", 1,
              "--out", tmp_path / "run", "--no-progress"))
    cfg, data = captured["cfg"], captured["dataset"]
    assert (cfg.task, cfg.method, cfg.seed) == ("crossing", "slfm", 1)
    assert cfg.model.width == 16  # the rest of the TOML still applies
    assert cfg.model.source == "fixed" and cfg.model.n_handles == 2  # the crossing task's defaults
    assert data.obs.shape[1] == 1 and data.actions.shape[1] == 2  # and its data


def test_toml_task_selects_the_task_object_without_options(captured, toml, tmp_path):
    ok(invoke("train", "--config", toml, "--out", tmp_path / "run", "--no-progress"))
    cfg, data = captured["cfg"], captured["dataset"]
    assert (cfg.task, cfg.method, cfg.seed) == ("avoiding", "fm", 5)
    assert cfg.data.obs_history == 3 and cfg.env.backend == "pointmass"  # avoiding defaults and resolution
    assert data.obs.shape[1] == 12  # avoiding data, not crossing data labelled avoiding


def test_one_explicit_option_beats_only_its_own_key(captured, toml, tmp_path):
    ok(invoke("train", "--config", toml, "--seed", 0, "--out", tmp_path / "run", "--no-progress"))
    cfg = captured["cfg"]
    assert (cfg.task, cfg.method, cfg.seed) == ("avoiding", "fm", 0)


def test_trained_checkpoint_is_stamped_with_the_explicit_task(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('task = "avoiding"\nseed = 4\n')
    out = tmp_path / "run"
    ok(invoke("train", "--config", path, "--task", "crossing", "--seed", 2, "--out", out, *TINY_CROSSING))
    ck = checkpoint.load(out, expect_task="crossing")
    assert ck.meta["task"] == "crossing" and ck.cfg.seed == 2 and ck.policy.obs_dim == 1


def test_toml_task_of_wrong_type_is_one_line(captured, tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("task = 5\n")
    single_error(invoke("train", "--config", path, "--out", tmp_path / "run"), "task")
    assert not captured


# --- 4: seeds outside 0..2**63-1 -------------------------------------------------------------------

@pytest.mark.parametrize("seed", [BIG_SEED, 2**63, -1])
def test_train_refuses_a_seed_out_of_range(captured, tmp_path, seed):
    out = tmp_path / "run"
    single_error(invoke("train", "--seed", seed, "--out", out, *TINY_CROSSING), "seed", "2**63-1")
    assert not captured and not out.exists()


def test_train_takes_the_largest_seed_and_its_streams_are_its_own(captured, tmp_path):
    ok(invoke("train", "--seed", config.MAX_SEED, "--out", tmp_path / "run", *TINY_CROSSING))
    assert captured["cfg"].seed == config.MAX_SEED
    draws = {s: rng.uniform(s, np.arange(4), 0, "x", 2).tobytes() for s in (0, 1, config.MAX_SEED)}
    assert len(set(draws.values())) == 3


def test_toml_seed_out_of_range_is_refused(captured, tmp_path):
    path = tmp_path / "run.toml"
    path.write_text("seed = -3\n")
    single_error(invoke("train", "--config", path, "--out", tmp_path / "run"), "seed")
    assert not captured


@pytest.mark.parametrize("seed", [BIG_SEED, -1])
def test_deploy_refuses_a_seed_out_of_range(crossing_ck, tmp_path, seed):
    single_error(invoke("deploy", "--checkpoint", crossing_ck, "--out", tmp_path / "o", "--seed", seed), "--seed")
    assert not (tmp_path / "o").exists()


def test_intervene_refuses_a_seed_out_of_range(avoiding_ck, tmp_path):
    single_error(invoke("intervene", "--checkpoint", avoiding_ck, "--out", tmp_path / "o", "--seed", BIG_SEED),
                 "--seed")
    assert not (tmp_path / "o").exists()


def test_sweep_refuses_a_seed_out_of_range(tmp_path, monkeypatch):
    monkeypatch.setattr("slfm_cli.sweep.sweep", lambda *a, **k: pytest.fail("sweep ran"))
    single_error(invoke("sweep", "--runs", tmp_path / "r", "--results", tmp_path / "s", "--seeds",
                        f"0,{BIG_SEED}"), "--seeds")


# --- 5: unbounded sizes refused up front -------------------------------------------------------------

@pytest.mark.parametrize("args,needle", [
    (["--episodes", 10**9], "--episodes"),
    (["--episodes", MAX_EPISODES + 1], "--episodes"),
    (["--episodes", 0], "--episodes"),
    (["--samples", 10**9], "--samples"),
    (["--paths", -1], "--paths"),
])
def test_deploy_refuses_unbounded_sizes(crossing_ck, tmp_path, args, needle):
    single_error(invoke("deploy", "--checkpoint", crossing_ck, "--out", tmp_path / "o", *args), needle)
    assert not (tmp_path / "o").exists()


def test_sweep_refuses_too_many_episodes(tmp_path, monkeypatch):
    monkeypatch.setattr("slfm_cli.sweep.sweep", lambda *a, **k: pytest.fail("sweep ran"))
    single_error(invoke("sweep", "--runs", tmp_path / "r", "--results", tmp_path / "s", "--episodes", 10**9),
                 "--episodes")


@pytest.mark.parametrize("args,needle", [(["--intervene-depths", "0.03,-0.15"], "--depths"),
                                         (["--intervene-depths", "0.9"], "--depths"),
                                         (["--intervene-window", "0"], "--intervene-window")])
def test_sweep_refuses_a_bad_protocol_setting_before_training(tmp_path, monkeypatch, args, needle):
    monkeypatch.setattr("slfm_cli.sweep.sweep", lambda *a, **k: pytest.fail("sweep ran"))
    single_error(invoke("sweep", "--runs", tmp_path / "r", "--results", tmp_path / "s", *args), needle)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("option", ["--workers", "--threads"])
def test_sweep_refuses_a_huge_pool(tmp_path, monkeypatch, option):
    monkeypatch.setattr("slfm_cli.sweep.sweep", lambda *a, **k: pytest.fail("sweep ran"))
    single_error(invoke("sweep", "--runs", tmp_path / "r", "--results", tmp_path / "s", option, 10**9), option)


@pytest.mark.parametrize("item", ["model.width=1000000", "model.n_steps=1000000", "model.depth=1000",
                                  "model.head_depth=1000", "model.time_features=1000", "model.time_features=-2",
                                  "model.time_features=0", "model.n_handles=1000", "train.threads=-1",
                                  "train.weight_decay=-1", "data.n_samples=1000000000000", "model.lift_dim=100000",
                                  "data.action_chunk=100000", "train.lr=inf", "model.sigma_min=nan"])
def test_train_refuses_unbounded_or_negative_config_values(captured, tmp_path, item):
    key = item.split("=")[0]
    single_error(invoke("train", "--out", tmp_path / "run", *TINY_CROSSING, "--set", item), key)
    assert not captured


# --- 6: output folders checked before any work ------------------------------------------------------

def _setpoints(tmp_path) -> Path:
    t = np.arange(5)
    path = tmp_path / "sp.parquet"
    pd.DataFrame({"episode": np.zeros(5, dtype=np.int64), "step": t, "des_x": 0.525 + 0 * t,
                  "des_y": -0.28 + 0.01 * t}).to_parquet(path)
    return path


# command name -> (argument list with OUT in the output option's place, the option, the work it must not reach)
COMMANDS = {
    "train": (lambda cks, tmp, out: ["train", "--out", out, *TINY_CROSSING], "--out", "slfm_cli.core.train.train"),
    "deploy crossing": (lambda cks, tmp, out: ["deploy", "--checkpoint", cks["crossing"], "--out", out],
                        "--out", "tasks.crossing.sample_crossing"),
    "deploy avoiding": (lambda cks, tmp, out: ["deploy", "--checkpoint", cks["avoiding"], "--out", out,
                                               "--episodes", 2, "--no-progress"],
                        "--out", "protocols.deploy.deploy"),
    "intervene": (lambda cks, tmp, out: ["intervene", "--checkpoint", cks["avoiding"], "--out", out,
                                         "--no-progress"], "--out", "protocols.intervene.intervene"),
    "replay": (lambda cks, tmp, out: ["replay", "--setpoints", _setpoints(tmp), "--backend", "pointmass",
                                      "--out", out], "--out", "tasks.avoiding_replay.replay"),
    "report": (lambda cks, tmp, out: ["report", tmp, "--out", out], "--out", "slfm_cli.report.build_report"),
    "sweep runs": (lambda cks, tmp, out: ["sweep", "--runs", out, "--results", tmp / "results"], "--runs",
                   "slfm_cli.sweep.sweep"),
    "sweep results": (lambda cks, tmp, out: ["sweep", "--runs", tmp / "runs", "--results", out], "--results",
                      "slfm_cli.sweep.sweep"),
}


@pytest.fixture
def cks(avoiding_ck, crossing_ck):
    return {"avoiding": avoiding_ck, "crossing": crossing_ck}


def _forbid(monkeypatch, target):
    def never(*args, **kw):
        raise AssertionError(f"{target} ran although the output folder is unusable")

    monkeypatch.setattr(target, never)


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", ["a file", "below a file", "not writable", "empty"])
def test_output_folder_is_checked_before_the_work(cks, tmp_path, monkeypatch, command, case):
    make_args, option, work = COMMANDS[command]
    _forbid(monkeypatch, work)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file")
    if case == "a file":
        out, needles = blocker, [str(blocker), "not a folder"]
    elif case == "below a file":
        out, needles = blocker / "sub", [str(blocker / "sub"), "cannot create"]
    elif case == "not writable":
        out, needles = tmp_path / "readonly", [str(tmp_path / "readonly"), "not writable"]
        real = tempfile.mkstemp

        def refused(*args, **kw):
            if str(kw.get("prefix", "")).startswith(".slfm-write-check") and Path(kw["dir"]) == out:
                raise PermissionError(13, "Permission denied")
            return real(*args, **kw)

        monkeypatch.setattr(tempfile, "mkstemp", refused)
    else:
        out, needles = "", ["empty"]
        monkeypatch.chdir(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    result = invoke(*make_args(cks, tmp_path, out))
    single_error(result, option, *needles)
    assert blocker.read_text() == "a file"
    after = sorted(p.name for p in tmp_path.iterdir())
    # nothing else written (a sweep creates --runs before it checks --results)
    assert set(after) - set(before) <= {"readonly", "sp.parquet", "runs"}


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder_is_one_error_line(crossing_ck, tmp_path, monkeypatch):
    _forbid(monkeypatch, "tasks.crossing.sample_crossing")
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    try:
        single_error(invoke("deploy", "--checkpoint", crossing_ck, "--out", out), str(out), "not writable")
    finally:
        out.chmod(0o700)


def test_output_check_leaves_no_probe_behind(crossing_ck, tmp_path):
    out = tmp_path / "fresh" / "nested"
    ok(invoke("deploy", "--checkpoint", crossing_ck, "--out", out, "--samples", 8, "--paths", 2))
    assert sorted(p.name for p in out.iterdir()) == ["crossing_paths-slfm-s0.parquet",
                                                     "crossing_samples-slfm-s0.parquet"]


def test_report_into_an_unwritable_default_folder_fails_before_reading(tmp_path, monkeypatch):
    real = tempfile.mkstemp

    def refused(*args, **kw):
        if str(kw.get("prefix", "")).startswith(".slfm-write-check"):
            raise PermissionError(13, "Permission denied")
        return real(*args, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", refused)
    _forbid(monkeypatch, "slfm_cli.report.build_report")
    single_error(invoke("report", tmp_path), "report folder", str(tmp_path), "not writable")


def test_report_of_a_missing_folder_is_still_named_by_the_report(tmp_path):
    single_error(invoke("report", tmp_path / "missing"), "folder not found")
    assert not (tmp_path / "missing").exists()


# --- 7: bad checkpoint metadata and --config files -----------------------------------------------------

def _rewrite_meta(src: Path, dst: Path, meta) -> Path:
    from safetensors.torch import load_file

    tensors = load_file(str(src / checkpoint.MODEL_FILE))
    dst.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(dst / checkpoint.MODEL_FILE), metadata={"slfm": json.dumps(meta)})
    return dst


def _meta(ck_dir: Path) -> dict:
    return checkpoint.load(ck_dir).meta


@pytest.mark.parametrize("case", ["list", "string", "no config", "epoch text", "huge width", "weights mismatch"])
def test_deploy_with_bad_checkpoint_metadata_is_one_error_line(crossing_ck, tmp_path, case):
    meta = _meta(crossing_ck)
    if case == "list":
        meta = [meta]
    elif case == "string":
        meta = "slfm"
    elif case == "no config":
        del meta["config"]
    elif case == "epoch text":
        meta["epoch"] = "7"
    elif case == "huge width":
        meta["config"]["model"]["width"] = 10**7
    else:
        meta["config"]["model"]["width"] = 32
    bad = _rewrite_meta(crossing_ck, tmp_path / "bad", meta)
    line = single_error(invoke("deploy", "--checkpoint", bad, "--out", tmp_path / "o"), str(bad))
    assert not (tmp_path / "o").exists(), line


@pytest.mark.parametrize("case", ["folder", "binary", "fifo"])
def test_unreadable_config_file_is_one_error_line(captured, tmp_path, case):
    path = tmp_path / "c.toml"
    if case == "folder":
        path.mkdir()
        needle = "folder"
    elif case == "binary":
        path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe" * 10)
        needle = "not a TOML text file"
    else:
        os.mkfifo(path)  # never opened: reading it would block
        needle = "not a regular file"
    single_error(invoke("train", "--config", path, "--out", tmp_path / "run"), str(path), needle)
    assert not captured

