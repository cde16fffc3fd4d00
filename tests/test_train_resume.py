"""Training resumes: --resume refuses what it cannot continue, and a checkpoint
write killed at any instant leaves a folder that --resume turns into the uninterrupted run."""

import json
import os
import shutil
from dataclasses import replace

import pyarrow.parquet as pq
import pytest
import safetensors.torch
import torch
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import checkpoint, config
from slfm_cli.core.tables import read_table, write_table
from slfm_cli.core.train import LOG_FILE, TrainingError, train
from tasks.crossing import CrossingTask

TASK = CrossingTask()
FILES = {checkpoint.MODEL_FILE, checkpoint.TRAIN_STATE_FILE, LOG_FILE}
CLI_TINY = ["--task", "crossing", "--seed", "0", "--set", "model.width=16", "--set", "model.depth=1",
            "--set", "data.n_samples=128", "--set", "train.batch_size=64", "--no-progress"]


def tiny_cfg(epochs=2, checkpoint_every=1):
    return config.build("crossing", "slfm", 0, TASK.defaults(), overrides={
        "model": {"width": 16, "depth": 1}, "data": {"n_samples": 128},
        "train": {"epochs": epochs, "batch_size": 64, "checkpoint_every": checkpoint_every}})


def run(cfg, out, **kw):
    return train(cfg, TASK.dataset(cfg, None), out, progress=False, **kw)


def assert_same_run(a, b):
    """Weights, optimizer state and log of two run folders are identical."""
    wa, wb = checkpoint.load(a).policy.state_dict(), checkpoint.load(b).policy.state_dict()
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    sa, sb = checkpoint.load_train_state(a), checkpoint.load_train_state(b)
    assert sa["epoch"] == sb["epoch"]
    for k, v in sa["optimizer"]["state"].items():
        for name, t in v.items():
            assert torch.equal(t, sb["optimizer"]["state"][k][name]), (k, name)
    la, lb = read_table(a / LOG_FILE)[0], read_table(b / LOG_FILE)[0]
    assert la.equals(lb), (la, lb)


def folder_bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def cli_train(out, *extra):
    return CliRunner().invoke(app, ["train", *CLI_TINY, "--out", str(out), *map(str, extra)])


# --- A: --resume never silently retrains over a finished model ---------------------------------

def test_resume_refuses_model_without_train_state(tmp_path):
    run(tiny_cfg(), tmp_path)
    (tmp_path / checkpoint.TRAIN_STATE_FILE).unlink()
    before = folder_bytes(tmp_path)
    with pytest.raises(TrainingError) as e:
        run(tiny_cfg(epochs=3), tmp_path, resume=True)
    msg = str(e.value)
    assert "\n" not in msg and checkpoint.TRAIN_STATE_FILE in msg and "another --out" in msg
    assert folder_bytes(tmp_path) == before  # the finished model and its log are untouched


def test_cli_resume_refuses_model_without_train_state(tmp_path):
    out = tmp_path / "run"
    assert cli_train(out, "--epochs", 1).exit_code == 0
    (out / checkpoint.TRAIN_STATE_FILE).unlink()
    before = folder_bytes(out)
    single_error(cli_train(out, "--epochs", 2, "--resume"), checkpoint.TRAIN_STATE_FILE, str(out))
    assert folder_bytes(out) == before


def test_cli_resume_refuses_unsafe_train_state_without_torch_advice(tmp_path):
    out = tmp_path / "run"
    assert cli_train(out, "--epochs", 1).exit_code == 0
    marker = tmp_path / "marker"

    class RunsShell:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    torch.save({"optimizer": RunsShell(), "epoch": 1}, out / checkpoint.TRAIN_STATE_FILE)
    result = cli_train(out, "--epochs", 2, "--resume")
    line = single_error(result, checkpoint.TRAIN_STATE_FILE, "system")
    assert "weights_only" not in result.output and "weights_only" not in line
    assert not marker.exists()


@pytest.mark.parametrize("make", ["missing", "empty"])
def test_resume_in_new_or_empty_folder_starts_fresh(tmp_path, make):
    cfg = tiny_cfg()
    run(cfg, tmp_path / "ref")
    out = tmp_path / "new"
    if make == "empty":
        out.mkdir()
    run(cfg, out, resume=True)
    assert_same_run(tmp_path / "ref", out)
    assert {p.name for p in out.iterdir()} == FILES


def test_resume_of_finished_run_does_nothing(tmp_path):
    cfg = tiny_cfg()
    run(cfg, tmp_path)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    result = run(cfg, tmp_path, resume=True)
    assert result.epochs == 2
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()} == before


def test_resume_refuses_optimizer_state_of_another_model(tmp_path):
    run(tiny_cfg(), tmp_path)
    state = checkpoint.load_train_state(tmp_path)
    state["optimizer"]["param_groups"] = []
    torch.save(state, tmp_path / checkpoint.TRAIN_STATE_FILE)
    with pytest.raises(TrainingError, match="does not fit the model") as e:
        run(tiny_cfg(epochs=3), tmp_path, resume=True)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("damage", ["missing", "short", "corrupt"])
def test_resume_refuses_a_log_that_misses_epochs(tmp_path, damage):
    # what the previous code left when killed between the checkpoint and the log write
    run(tiny_cfg(), tmp_path)
    log = tmp_path / LOG_FILE
    if damage == "missing":
        log.unlink()
    elif damage == "short":
        df, meta = read_table(log)
        write_table(df.iloc[:1], log, "train_log", meta["config"])
    else:
        log.write_bytes(log.read_bytes()[:40])
    with pytest.raises(TrainingError, match=LOG_FILE) as e:
        run(tiny_cfg(epochs=3), tmp_path, resume=True)
    assert "\n" not in str(e.value)


# --- B: folders written before the atomic writes keep loading and resuming --------------------

def test_plain_three_file_folder_resumes_bit_for_bit(tmp_path):
    """A folder holding just the three files, written by the plain writers the previous code used."""
    full = tiny_cfg(epochs=4, checkpoint_every=2)
    run(full, tmp_path / "full")
    half = replace(full, train=replace(full.train, epochs=2))
    run(half, tmp_path / "half")
    old = tmp_path / "old"
    old.mkdir()
    ck = checkpoint.load(tmp_path / "half")
    tensors = {k: v.contiguous() for k, v in ck.policy.state_dict().items()}
    safetensors.torch.save_file(tensors, str(old / checkpoint.MODEL_FILE),
                                metadata={"slfm": json.dumps(ck.meta, sort_keys=True)})
    torch.save(checkpoint.load_train_state(tmp_path / "half"), old / checkpoint.TRAIN_STATE_FILE)
    df, meta = read_table(tmp_path / "half" / LOG_FILE)
    write_table(df, old / LOG_FILE, "train_log", meta["config"])
    assert {p.name for p in old.iterdir()} == FILES
    for where in (old, old / checkpoint.MODEL_FILE):
        assert checkpoint.load(where).epoch == 2
    run(full, old, resume=True)
    assert_same_run(tmp_path / "full", old)


# --- B: a checkpoint write killed at any instant -----------------------------------------------

class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs in the killed process."""


WRITERS = {"save_file", "save", "write_table"}  # calls that write a file's bytes


def instrument(monkeypatch, on_call):
    """Call on_call(n, name, args) before every file-system mutation made while training."""
    targets = [(os, "replace"), (os, "rename"), (os, "rmdir"), (os, "unlink"), (os, "mkdir"),
               (torch, "save"), (safetensors.torch, "save_file"), (pq, "write_table")]
    state = {"n": 0, "busy": False}
    for module, name in targets:
        real = getattr(module, name)

        def wrapper(*args, _real=real, _name=name, **kwargs):
            if state["busy"]:
                return _real(*args, **kwargs)
            state["n"] += 1
            state["busy"] = True
            try:
                return on_call(state["n"], _name, _real, args, kwargs)
            finally:
                state["busy"] = False

        monkeypatch.setattr(module, name, wrapper)
    return state


def killed_copy(out, snapshot, k, partial, monkeypatch, train_fn):
    """Run train_fn, kill it at the k-th mutation and copy out as the kill leaves it on disk.

    partial: the k-th call (a writer) wrote only half of its file when the kill came.
    """
    def on_call(n, name, real, args, kwargs):
        if n != k:
            return real(*args, **kwargs)
        if partial:
            real(*args, **kwargs)
            target = args[1]
            blob = open(target, "rb").read()
            with open(target, "wb") as fh:
                fh.write(blob[: len(blob) // 2])
        if out.exists():
            shutil.copytree(out, snapshot, symlinks=True)
        else:
            snapshot.mkdir()
        raise Killed(f"killed at call {k} ({name})")

    with monkeypatch.context() as m:
        instrument(m, on_call)
        with pytest.raises(Killed):
            train_fn()


def test_checkpoint_write_killed_anywhere_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    cfg = tiny_cfg(epochs=2, checkpoint_every=1)  # the first write and one over an existing checkpoint
    ref = tmp_path / "ref"
    calls = []
    with monkeypatch.context() as m:
        instrument(m, lambda n, name, real, a, kw: (calls.append(name), real(*a, **kw))[1])
        run(cfg, ref)
    assert {p.name for p in ref.iterdir()} == FILES
    assert calls.count("save_file") == 2 and "replace" in calls
    cases = [(k, False) for k in range(1, len(calls) + 1)]
    cases += [(k, True) for k, name in enumerate(calls, 1) if name in WRITERS]
    seen_mixed = 0
    for k, partial in cases:
        out, snap = tmp_path / f"cut-{k}-{partial}", tmp_path / f"snap-{k}-{partial}"
        killed_copy(out, snap, k, partial, monkeypatch, lambda out=out: run(cfg, out))
        model = snap / checkpoint.MODEL_FILE
        if model.exists():  # whatever the kill left, the model file itself is complete
            assert checkpoint.load(snap).epoch in (1, 2), (k, partial)
        commit = snap / checkpoint.COMMIT_DIR
        seen_mixed += commit.is_dir() and any((snap / f).exists() for f in FILES)
        run(cfg, snap, resume=True)
        assert_same_run(ref, snap)
        assert {p.name for p in snap.iterdir()} == FILES, (k, partial)
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(snap)
    assert seen_mixed  # some kills came between the moves of the committed files


def test_recovery_killed_anywhere_still_resumes(tmp_path, monkeypatch):
    """A kill during the roll-forward of a committed write, then a kill during its recovery."""
    cfg = tiny_cfg(epochs=2, checkpoint_every=1)
    ref = tmp_path / "ref"
    run(cfg, ref)
    calls = []
    with monkeypatch.context() as m:
        instrument(m, lambda n, name, real, a, kw: (calls.append((name, a)), real(*a, **kw))[1])
        run(cfg, tmp_path / "count")
    # the last commit of the run: pending -> commit; kill right after it
    commit_calls = [i for i, (name, a) in enumerate(calls, 1)
                    if name == "replace" and str(a[1]).endswith(checkpoint.COMMIT_DIR)]
    assert len(commit_calls) == 2
    first = tmp_path / "first"
    killed_copy(tmp_path / "cut", first, commit_calls[-1] + 2, False, monkeypatch, lambda: run(cfg, tmp_path / "cut"))
    assert (first / checkpoint.COMMIT_DIR).is_dir()
    rec = []
    with monkeypatch.context() as m:
        probe = tmp_path / "probe"
        shutil.copytree(first, probe)
        instrument(m, lambda n, name, real, a, kw: (rec.append(name), real(*a, **kw))[1])
        checkpoint.recover(probe)
    assert len(rec) >= 3
    for j in range(1, len(rec) + 1):
        work, snap = tmp_path / f"work-{j}", tmp_path / f"snap-{j}"
        shutil.copytree(first, work)
        killed_copy(work, snap, j, False, monkeypatch, lambda work=work: checkpoint.recover(work))
        run(cfg, snap, resume=True)
        assert_same_run(ref, snap)
        assert {p.name for p in snap.iterdir()} == FILES


def test_failed_write_keeps_the_previous_checkpoint_whole(tmp_path, monkeypatch):
    cfg = tiny_cfg(epochs=2, checkpoint_every=1)
    half = replace(cfg, train=replace(cfg.train, epochs=1))
    run(half, tmp_path)
    before = folder_bytes(tmp_path)

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pq, "write_table", full_disk)
    with pytest.raises(OSError, match="No space"):
        run(cfg, tmp_path, resume=True)
    assert folder_bytes(tmp_path) == before
    assert {p.name for p in tmp_path.iterdir()} == FILES
