"""Run folders and the files in them, through training, deployment, sweeps and the protocol's parts: stale sweep
tables, a deployment killed while writing, two trainings on one folder, cut parts, files swapped in from
another run, a checkpoint header naming another task, the wrong file passed as a checkpoint, and a resume
asked for fewer epochs than the run holds."""

from __future__ import annotations

import json
import math
import shutil
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import safetensors.torch
from cli_errors import single_error
from plugins import write_distribution
from typer.testing import CliRunner

import protocols.intervene as iv_mod
from protocols.intervene import InterveneConfig, intervene, parse_pairs
from slfm_cli import sweep as sweep_mod
from slfm_cli.cli import app
from slfm_cli.core import checkpoint
from slfm_cli.core.config import build
from slfm_cli.core.data import Normalizer
from slfm_cli.core.methods import build_policy
from slfm_cli.core.tables import read_table
from slfm_cli.core.task_contract import Evaluation
from slfm_cli.core.train import LOG_FILE, TrainingError, train
from tasks.avoiding_task import AvoidingTask
from tasks.crossing import CrossingTask
from tasks.registry import load_checkpoint

runner = CliRunner()
CROSSING = ["--task", "crossing", "--set", "model.width=16", "--set", "model.depth=1",
            "--set", "data.n_samples=128", "--set", "train.batch_size=64", "--no-progress"]
AV_TINY = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
           "data": {"source": "scripted", "n_demos": 4}, "env": {"backend": "pointmass"}}


def cli_train(out, *extra):
    return runner.invoke(app, ["train", *CROSSING, "--out", str(out), *map(str, extra)])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two finished 2-epoch crossing runs of different seeds."""
    root = tmp_path_factory.mktemp("runs")
    for seed in (0, 1):
        result = cli_train(root / f"s{seed}", "--seed", seed, "--epochs", 2)
        assert result.exit_code == 0, result.output
    return root


@pytest.fixture
def run_a(runs, tmp_path):
    out = tmp_path / "a"
    shutil.copytree(runs / "s0", out)
    return out


@pytest.fixture(scope="module")
def av_ck(tmp_path_factory):
    """An untrained Avoiding checkpoint on the point mass (enough for deployment and header checks)."""
    root = tmp_path_factory.mktemp("av")
    cfg = build("avoiding", "slfm", 0, AvoidingTask().defaults(), overrides=AV_TINY)
    policy = build_policy(cfg, 12, 8)
    checkpoint.save(root, policy, cfg, Normalizer(np.zeros(12), np.ones(12)),
                    Normalizer(np.zeros(8), np.full(8, 0.01)), epoch=1)
    return root


# --- sweep: a step is skipped only when its table was made by exactly this step's inputs ---------

def sweep_args(tmp_path, epochs):
    return ["sweep", "--task", "crossing", "--methods", "fm", "--seeds", "0", "--runs", str(tmp_path / "runs"),
            "--results", str(tmp_path / "res"), "--set", f"train.epochs={epochs}", "--set", "data.n_samples=64",
            "--set", "model.width=16", "--no-report"]


def test_sweep_reruns_steps_whose_checkpoint_changed_and_skips_an_unchanged_rerun(tmp_path):
    table = tmp_path / "res" / "crossing_samples-fm-s0.parquet"
    assert runner.invoke(app, sweep_args(tmp_path, 1)).exit_code == 0
    assert read_table(table)[1]["config"]["train"]["epochs"] == 1
    again = runner.invoke(app, sweep_args(tmp_path, 2))
    assert again.exit_code == 0, again.output
    assert checkpoint.load(tmp_path / "runs" / "fm-s0").epoch == 2
    assert read_table(table)[1]["config"]["train"]["epochs"] == 2  # made from the 2-epoch model
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "res").glob("*.parquet")}
    assert runner.invoke(app, sweep_args(tmp_path, 2)).exit_code == 0
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "res").glob("*.parquet")} == stamp  # nothing redone


def test_sweep_step_inputs_name_its_options_and_the_checkpoint(tmp_path):
    def deploy_step(**kw):
        job = sweep_mod.SweepJob("avoiding", "slfm", 0, tmp_path / "runs", tmp_path / "res", **kw)
        return job.steps()[1], job.run_dir

    (cmd16, table), run_dir = deploy_step(episodes=16)
    (cmd32, _), _ = deploy_step(episodes=32)
    (cmd_nt, _), _ = deploy_step(episodes=16, trajectories=False)
    run_dir.mkdir(parents=True)
    (run_dir / checkpoint.MODEL_FILE).write_bytes(b"weights of epoch 8")
    inputs = sweep_mod.step_inputs(cmd16, run_dir)
    assert len({inputs, sweep_mod.step_inputs(cmd32, run_dir), sweep_mod.step_inputs(cmd_nt, run_dir)}) == 3
    table.parent.mkdir(parents=True)
    table.write_bytes(b"the table")
    assert not sweep_mod.is_current(table, inputs)  # a table nobody recorded (an older sweep's) is rerun
    sweep_mod._write_record(table, inputs)
    assert sweep_mod.is_current(table, inputs)
    (run_dir / checkpoint.MODEL_FILE).write_bytes(b"weights of epoch 12")
    assert not sweep_mod.is_current(table, sweep_mod.step_inputs(cmd16, run_dir))
    table.write_bytes(b"a table written by hand since")
    assert not sweep_mod.is_current(table, inputs)


# --- deploy: the tables of one deployment are committed as one unit ------------------------------

class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs in the killed process."""


def av_deploy(ck, out, episodes):
    return runner.invoke(app, ["deploy", "--checkpoint", str(ck), "--out", str(out), "--episodes", str(episodes),
                               "--no-progress"])


def test_deploy_killed_while_writing_keeps_the_older_deployment_whole(av_ck, tmp_path, monkeypatch):
    assert av_deploy(av_ck, tmp_path, 3).exit_code == 0
    episodes, steps = tmp_path / "avoiding_episodes-slfm-s0.parquet", tmp_path / "avoiding_steps-slfm-s0.parquet"
    before = {p.name: p.read_bytes() for p in (episodes, steps)}
    real, calls = pq.write_table, []

    def killed_on_the_second_table(*args, **kw):
        calls.append(args[1])
        if len(calls) == 2:
            raise Killed
        return real(*args, **kw)

    with monkeypatch.context() as m:
        m.setattr(pq, "write_table", killed_on_the_second_table)
        with pytest.raises(Killed):
            av_deploy(av_ck, tmp_path, 2)
    assert {p.name: p.read_bytes() for p in (episodes, steps)} == before  # still the older deployment, whole
    legacy_tmp = tmp_path / f".{steps.name}.abc123.tmp"  # what the previous code left when killed
    legacy_tmp.write_bytes(b"half a table")
    result = av_deploy(av_ck, tmp_path, 2)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([episodes.name, steps.name])  # no temp file left
    (ep_df, ep_meta), (st_df, st_meta) = read_table(episodes), read_table(steps)
    assert len(ep_df) == 2 and set(st_df.episode) == {0, 1}
    assert ep_meta["deployment"] == st_meta["deployment"]


# --- train: one run writes a folder at a time ----------------------------------------------------

def test_second_train_on_a_folder_in_use_is_one_error(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    with checkpoint.run_lock(out):  # a first training holding the folder
        single_error(cli_train(out, "--seed", 1, "--epochs", 1), "in use", str(out))
        single_error(cli_train(out, "--seed", 0, "--epochs", 1, "--resume"), "in use")
    assert not any(out.iterdir())
    assert cli_train(out, "--seed", 1, "--epochs", 1).exit_code == 0  # free again once it ends


def test_a_fresh_run_never_overwrites_a_checkpoint_that_appeared_meanwhile(run_a):
    cfg = build("crossing", "slfm", 1, CrossingTask().defaults(), overrides={
        "model": {"width": 16, "depth": 1}, "data": {"n_samples": 128}, "train": {"epochs": 1, "batch_size": 64}})
    before = (run_a / checkpoint.MODEL_FILE).read_bytes()
    with pytest.raises(TrainingError, match="already holds a checkpoint"):
        train(cfg, CrossingTask().dataset(cfg, None), run_a, progress=False)
    assert (run_a / checkpoint.MODEL_FILE).read_bytes() == before


# --- intervene: parts carry their row count and digest, checked on resume ------------------------

class Fakes:
    def find(self, ck, cfg, protocol, evaluation, timing=None):
        n = 6
        return pd.DataFrame({"state_id": np.arange(n), "decision_rule": "band", "decision_depth": math.nan,
                             "episode": np.arange(n), "decision_call": np.zeros(n, dtype=np.int64),
                             "decision_step": np.zeros(n, dtype=np.int64), "decision_entropy": np.ones(n)})

    def chunk(self, ck, task, cfg, states, evaluation, timing=None):
        rows = np.repeat(states.state_id.to_numpy(), 3)
        return pd.DataFrame({"state_id": rows, "future_sep_m": rows * 0.5})


def halve_rows(path):
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows // 2), path)  # the schema metadata is kept


@pytest.mark.parametrize("cut", ["part-0001.parquet", "states.parquet"])
def test_a_cut_part_is_recomputed_on_resume(tmp_path, monkeypatch, cut):
    fakes = Fakes()
    monkeypatch.setattr(iv_mod, "find_matched_states", fakes.find)
    monkeypatch.setattr(iv_mod, "run_chunk", fakes.chunk)
    ck = SimpleNamespace(cfg=build("avoiding", "slfm", 0, AvoidingTask().defaults(), overrides=AV_TINY), epoch=1)
    cfg = InterveneConfig(pairs=parse_pairs("all", 4), window=2, n_states=6, candidates=8, chunk=2, seed=0)
    task = AvoidingTask()
    where = (task, cfg, task.protocol({}), Evaluation(make=lambda: None,
                                                      protocol_columns={"backend": "pointmass", "l3_radius": 0.025}))
    full, _ = intervene(ck, *where, tmp_path / "full", "t", progress=False)
    real, n_parts = fakes.chunk, []

    def killed_after_two_parts(*args, **kw):
        n_parts.append(1)
        if len(n_parts) == 3:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(iv_mod, "run_chunk", killed_after_two_parts)
    with pytest.raises(KeyboardInterrupt):
        intervene(ck, *where, tmp_path / "cut", "t", progress=False)
    halve_rows(tmp_path / "cut" / ".intervene-t" / cut)
    monkeypatch.setattr(iv_mod, "run_chunk", real)
    target, timing = intervene(ck, *where, tmp_path / "cut", "t", progress=False)
    assert pd.read_parquet(target).equals(pd.read_parquet(full))  # 18 rows, as the uninterrupted run
    assert timing["recomputed_parts"] == [cut]


# --- the three files of a checkpoint name one run ------------------------------------------------

@pytest.mark.parametrize("name", [checkpoint.TRAIN_STATE_FILE, LOG_FILE])
def test_a_file_of_another_run_is_refused(runs, run_a, name):
    shutil.copy(runs / "s1" / name, run_a / name)
    before = {p.name: p.read_bytes() for p in run_a.iterdir()}
    single_error(cli_train(run_a, "--seed", 0, "--epochs", 3, "--resume"), name, "another run")
    assert {p.name: p.read_bytes() for p in run_a.iterdir()} == before
    with pytest.raises(checkpoint.CheckpointError, match=name):
        checkpoint.load(run_a)
    out = run_a.parent / "res"
    single_error(runner.invoke(app, ["deploy", "--checkpoint", str(run_a), "--out", str(out), "--samples", "8"]),
                 name)


# --- a header naming another task; the wrong file of a run ---------------------------------------

def test_header_naming_another_task_is_one_error(av_ck, tmp_path):
    with safetensors.safe_open(str(av_ck / checkpoint.MODEL_FILE), framework="pt") as fh:
        meta = json.loads(fh.metadata()["slfm"])
    meta["task"] = meta["config"]["task"] = "pusht"
    bad = tmp_path / "bad"
    bad.mkdir()
    safetensors.torch.save_file(safetensors.torch.load_file(str(av_ck / checkpoint.MODEL_FILE)),
                                str(bad / checkpoint.MODEL_FILE), metadata={"slfm": json.dumps(meta)})
    with pytest.raises(checkpoint.CheckpointError, match="obs_dim is 12, but task 'pusht' has 60"):
        load_checkpoint(bad)
    for command in (["deploy", "--episodes", "2"], ["intervene"], ["sources"]):
        result = runner.invoke(app, [command[0], "--checkpoint", str(bad), "--out", str(tmp_path / "o"),
                                     *command[1:]])
        single_error(result, "pusht", "obs_dim")


@pytest.mark.parametrize("name", [checkpoint.TRAIN_STATE_FILE, LOG_FILE])
def test_deploying_the_wrong_file_of_a_run_names_what_to_pass(run_a, tmp_path, name):
    result = runner.invoke(app, ["deploy", "--checkpoint", str(run_a / name), "--out", str(tmp_path / "o")])
    line = single_error(result, "not its model", str(run_a / checkpoint.MODEL_FILE))
    assert "corrupt" not in line


# --- --resume with fewer or as many epochs as the run holds --------------------------------------

def test_resume_with_fewer_epochs_is_refused_and_with_as_many_says_nothing_was_trained(run_a):
    before = {p.name: p.read_bytes() for p in run_a.iterdir()}
    single_error(cli_train(run_a, "--seed", 0, "--epochs", 1, "--resume"), "already holds 2 epochs",
                 "nothing trained")
    same = cli_train(run_a, "--seed", 0, "--epochs", 2, "--resume")
    assert same.exit_code == 0 and "nothing trained" in same.stdout and "already holds all 2 epochs" in same.stdout
    assert {p.name: p.read_bytes() for p in run_a.iterdir()} == before
    assert checkpoint.load(run_a).epoch == 2


# --- a policy's outputs out of range: handles refused, far actions counted and flagged -----------

PLUGIN_HEAD = "from slfm_cli.core.policy import FMPolicy, SLFMPolicy\n\n\n"


def register_plugin(tmp_path, monkeypatch, package: str, body: str) -> None:
    module = package.replace("-", "_")
    (tmp_path / f"{module}.py").write_text(PLUGIN_HEAD + body)
    write_distribution(tmp_path, package, {"bad": f"{module}:Bad"})
    monkeypatch.syspath_prepend(str(tmp_path))


def test_a_method_returning_handles_out_of_range_is_refused_naming_it(tmp_path, monkeypatch):
    register_plugin(tmp_path, monkeypatch, "slfm-handles-99", (
        "class Bad(SLFMPolicy):\n    label = 'Bad'\n\n"
        "    def sample(self, obs, handle_u, eps, handle=None, return_path=False):\n"
        "        out = super().sample(obs, handle_u, eps, handle, return_path)\n"
        "        out.handle = out.handle + 99\n        return out\n"))
    result = cli_train(tmp_path / "run", "--method", "bad", "--epochs", 1)
    single_error(result, "package 'slfm-handles-99'", "returns handles outside [0, 2)", "got 99 to 100")
    assert not (tmp_path / "run" / checkpoint.MODEL_FILE).exists()


def test_actions_far_outside_the_training_actions_are_counted_per_episode_and_flagged(av_ck, tmp_path,
                                                                                      monkeypatch):
    register_plugin(tmp_path, monkeypatch, "slfm-far-actions", (
        "class Bad(FMPolicy):\n    label = 'Bad'\n\n"
        "    def sample(self, obs, handle_u, eps, handle=None, return_path=False):\n"
        "        out = super().sample(obs, handle_u, eps, handle, return_path)\n"
        "        out.action = out.action + 1e5\n        return out\n"))
    cfg = build("avoiding", "bad", 0, AvoidingTask().defaults(), overrides=AV_TINY)
    far_ck = tmp_path / "far"
    checkpoint.save(far_ck, build_policy(cfg, 12, 8), cfg, Normalizer(np.zeros(12), np.ones(12)),
                    Normalizer(np.zeros(8), np.full(8, 0.01)), epoch=1)
    for ck, out in ((av_ck, tmp_path / "ok"), (far_ck, tmp_path / "bad")):
        assert av_deploy(ck, out, 3).exit_code == 0
    ok = pd.read_parquet(tmp_path / "ok" / "avoiding_episodes-slfm-s0.parquet")
    bad = pd.read_parquet(tmp_path / "bad" / "avoiding_episodes-bad-s0.parquet")
    assert (ok.far_actions == 0).all()
    assert (bad.far_actions == bad.n_calls).all() and (bad.n_calls > 0).all()
    for folder in ("ok", "bad"):
        assert runner.invoke(app, ["report", str(tmp_path / folder), "--out", str(tmp_path / f"r-{folder}")]
                             ).exit_code == 0
    assert "Episodes to check" not in (tmp_path / "r-ok" / "report.md").read_text()
    flagged = [line for line in (tmp_path / "r-bad" / "report.md").read_text().splitlines()
               if "Episodes to check" in line]
    assert len(flagged) == 1 and "avoiding_episodes-bad-s0.parquet` (3 with far actions, 0 unstable)" in flagged[0]


def test_a_deployments_tables_record_their_rows_and_checkpoint_digests(av_ck, tmp_path):
    import hashlib

    from slfm_cli.core.tables import ROWS_DIGEST, rows_digest

    assert av_deploy(av_ck, tmp_path, 2).exit_code == 0
    model = hashlib.sha256((av_ck / checkpoint.MODEL_FILE).read_bytes()).hexdigest()
    for path in tmp_path.glob("*.parquet"):
        meta = read_table(path, check_rows=True)[1]
        assert meta["checkpoint_sha256"] == model
        assert meta[ROWS_DIGEST] == rows_digest(pq.read_table(path))
