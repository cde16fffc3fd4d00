"""`slfm intervene`'s resumable parts: parts carry the run identity and
are never reused by a run with other arguments, two runs on one parts folder are locked against
each other (a dead run's lock never blocks), and a failed search leaves nothing that refuses the
next run."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from cli_errors import single_error
from typer.testing import CliRunner

import protocols.intervene as iv_mod
from protocols.intervene import InterveneConfig, intervene, parse_pairs
from slfm_cli.cli import app
from slfm_cli.core import checkpoint
from slfm_cli.core.config import ConfigError, build
from slfm_cli.core.data import Normalizer
from slfm_cli.core.methods import build_policy
from slfm_cli.core.tables import write_table
from slfm_cli.core.task_contract import Evaluation
from tasks.avoiding_task import AvoidingTask

TASK = AvoidingTask()
TINY = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
        "data": {"source": "scripted", "n_demos": 4}, "env": {"backend": "pointmass"}}
# the table's identity columns of a point-mass run; the fakes below never build its simulator
EVALUATION = Evaluation(make=lambda: None, protocol_columns={"backend": "pointmass", "l3_radius": 0.025})
runner = CliRunner()


def tiny_ck():
    return SimpleNamespace(cfg=build("avoiding", "slfm", 0, TASK.defaults(), overrides=TINY), epoch=1)


def cfg_for(**kw) -> InterveneConfig:
    base = {"pairs": parse_pairs("all", 4), "window": 2, "n_states": 6, "candidates": 8, "chunk": 2, "seed": 0}
    return InterveneConfig(**{**base, **kw})


class Fakes:
    """Stand-ins for the search and the branches: tables that name the arguments that made them."""

    def __init__(self, n_states=6, interrupt_at=None):
        self.n_states, self.interrupt_at, self.chunks, self.searches = n_states, interrupt_at, [], 0

    def find(self, ck, cfg, protocol, evaluation, timing=None):
        self.searches += 1
        n = self.n_states
        return pd.DataFrame({"state_id": np.arange(n), "decision_rule": "band", "decision_depth": math.nan,
                             "episode": np.arange(n), "decision_call": np.zeros(n, dtype=np.int64),
                             "decision_step": np.zeros(n, dtype=np.int64), "decision_entropy": np.ones(n)})

    def chunk(self, ck, task, cfg, states, evaluation, timing=None):
        self.chunks.append(states.state_id.tolist())
        if self.interrupt_at is not None and len(self.chunks) == self.interrupt_at:
            raise KeyboardInterrupt
        return pd.DataFrame({"state_id": states.state_id.to_numpy(), "window": cfg.window,
                             "future_sep_m": 0.0})


@pytest.fixture
def fakes(monkeypatch):
    def install(**kw):
        f = Fakes(**kw)
        monkeypatch.setattr(iv_mod, "find_matched_states", f.find)
        monkeypatch.setattr(iv_mod, "run_chunk", f.chunk)
        return f
    return install


def run(out, cfg=None, tag="t"):
    return intervene(tiny_ck(), TASK, cfg or cfg_for(), TASK.protocol({}), EVALUATION, out, tag, progress=False)


def interrupted(fakes, out, cfg=None):
    """A run killed while computing its second part: states and part 0 are left."""
    fakes(interrupt_at=2)
    with pytest.raises(KeyboardInterrupt):
        run(out, cfg)
    parts = out / ".intervene-t"
    assert sorted(p.name for p in parts.glob("*.parquet")) == ["part-0000.parquet", "states.parquet"]
    return parts


def run_id_of(path):
    return json.loads(pq.read_schema(path).metadata[b"slfm"]).get("run_id")


def listing(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


# --- run identity in every part -------------------------------------------------------------------

def test_every_part_carries_the_identity_of_its_arguments(fakes, tmp_path):
    parts = interrupted(fakes, tmp_path / "a")
    ids = {run_id_of(p) for p in parts.glob("*.parquet")}
    assert len(ids) == 1 and isinstance(next(iter(ids)), str) and len(next(iter(ids))) >= 16
    other = interrupted(fakes, tmp_path / "b", cfg_for(window=3))
    assert {run_id_of(p) for p in other.glob("*.parquet")} != ids


def test_parts_without_args_json_are_not_reused_by_other_arguments(fakes, tmp_path):
    """As a kill during the old final rmtree left them (args.json removed first): other arguments
    are refused, the same arguments resume from the parts."""
    parts = interrupted(fakes, tmp_path)
    (parts / "args.json").unlink()
    before = listing(parts)
    f = fakes()
    with pytest.raises(ConfigError) as err:
        run(tmp_path, cfg_for(window=3))
    msg = str(err.value)
    assert "other arguments" in msg and str(parts) in msg and "\n" not in msg
    assert f.chunks == [] and f.searches == 0 and listing(parts) == before  # nothing used, nothing touched
    path, _ = run(tmp_path)  # the arguments that made the parts
    assert f.chunks == [[2, 3], [4, 5]] and f.searches == 0
    table = pd.read_parquet(path)
    assert table.state_id.tolist() == list(range(6)) and (table.window == 2).all()


@pytest.mark.parametrize("foreign", ["other arguments", "no identity"])
def test_a_part_of_another_identity_is_refused(fakes, tmp_path, foreign):
    parts = interrupted(fakes, tmp_path / "mine")
    if foreign == "other arguments":
        theirs = interrupted(fakes, tmp_path / "theirs", cfg_for(window=3))
        shutil.copy(theirs / "part-0000.parquet", parts / "part-0001.parquet")
    else:  # a part written without the identity (an older slfm)
        write_table(pd.DataFrame({"state_id": [2, 3]}), parts / "part-0001.parquet", "intervene_part")
    f = fakes()
    with pytest.raises(ConfigError) as err:
        run(tmp_path / "mine")
    msg = str(err.value)
    assert "part-0001.parquet" in msg and "other arguments" in msg and "\n" not in msg
    assert f.chunks == []


def test_states_of_another_identity_are_refused(fakes, tmp_path):
    parts = interrupted(fakes, tmp_path / "mine")
    theirs = interrupted(fakes, tmp_path / "theirs", cfg_for(window=3))
    (parts / "args.json").unlink()
    for p in parts.glob("*.parquet"):
        p.unlink()
    shutil.copy(theirs / "states.parquet", parts / "states.parquet")
    with pytest.raises(ConfigError, match="states.parquet"):
        run(tmp_path / "mine")


# --- removal of the parts ---------------------------------------------------------------------------

def test_kill_while_removing_the_parts_leaves_nothing_reusable(fakes, tmp_path, monkeypatch):
    f = fakes()
    real = shutil.rmtree
    state = {"killed": False}

    def killed_once(path, *args, **kw):
        if not state["killed"]:
            state["killed"] = True
            raise KeyboardInterrupt  # the kill, before anything was deleted
        return real(path, *args, **kw)

    monkeypatch.setattr(iv_mod.shutil, "rmtree", killed_once)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path)
    monkeypatch.setattr(iv_mod.shutil, "rmtree", real)
    assert (tmp_path / "avoiding_interventions-t.parquet").exists()
    assert not (tmp_path / ".intervene-t").exists()  # moved aside before the delete
    trash = list(tmp_path.glob(".intervene-t.trash-*"))
    assert len(trash) == 1 and (trash[0] / "part-0000.parquet").exists()
    f.chunks.clear()
    path, _ = run(tmp_path, cfg_for(window=3))  # other arguments: a fresh run, no refusal
    assert f.chunks == [[0, 1], [2, 3], [4, 5]] and (pd.read_parquet(path).window == 3).all()
    assert not list(tmp_path.glob(".intervene-t*"))  # the trash went with it


def test_finished_run_leaves_no_parts(fakes, tmp_path):
    fakes()
    path, _ = run(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


# --- the lock ---------------------------------------------------------------------------------------

def test_second_run_on_the_same_parts_is_refused_while_the_first_writes(fakes, tmp_path, monkeypatch):
    f = fakes()
    seen = {}
    real_chunk = f.chunk

    def chunk_with_a_second_run(*args, **kw):
        if "error" not in seen:
            parts = tmp_path / ".intervene-t"
            before = listing(parts)
            with pytest.raises(ConfigError) as err:
                run(tmp_path, cfg_for(window=3))
            seen["error"] = str(err.value)
            assert listing(parts) == before
        return real_chunk(*args, **kw)

    monkeypatch.setattr(iv_mod, "run_chunk", chunk_with_a_second_run)
    path, _ = run(tmp_path)
    msg = seen["error"]
    assert msg.startswith("another slfm intervene is writing") and str(tmp_path / ".intervene-t") in msg
    assert "wait for it or use another --out" in msg and "\n" not in msg
    assert pd.read_parquet(path).state_id.tolist() == list(range(6))


HOLD_LOCK = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, str(os.getpid()).encode())
print("locked", flush=True)
time.sleep(120)
"""


def hold_lock(parts):
    parts.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, str(parts / iv_mod.LOCK_FILE)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_lock_held_by_another_process_is_one_error_naming_it(fakes, tmp_path):
    f = fakes()
    proc = hold_lock(tmp_path / ".intervene-t")
    try:
        with pytest.raises(ConfigError) as err:
            run(tmp_path)
        assert f"(pid {proc.pid})" in str(err.value) and "another slfm intervene" in str(err.value)
        assert f.searches == 0
    finally:
        proc.kill()
        proc.wait()
    # the holder died: its lock went with it, the lock file left behind blocks nothing
    assert (tmp_path / ".intervene-t" / iv_mod.LOCK_FILE).exists()
    path, _ = run(tmp_path)
    assert path.exists() and f.searches == 1


# --- failures that leave the folder -------------------------------------------------------------

def test_no_matched_state_leaves_no_parts_folder(fakes, tmp_path):
    f = fakes(n_states=0)
    with pytest.raises(ConfigError, match="no matched decision state found"):
        run(tmp_path, cfg_for(entropy_threshold=0.9))
    assert not list(tmp_path.glob(".intervene-*"))
    f.n_states = 6
    path, _ = run(tmp_path, cfg_for(entropy_threshold=0.1))  # what the error says to do works
    assert pd.read_parquet(path).state_id.tolist() == list(range(6))


@pytest.mark.parametrize("content", [b"", b"{not json", b"[1, 2]", b"\xff\xfe\x00"])
def test_empty_or_corrupt_args_json_is_one_error(fakes, tmp_path, content):
    parts = interrupted(fakes, tmp_path)
    (parts / "args.json").write_bytes(content)
    with pytest.raises(ConfigError) as err:
        run(tmp_path)
    msg = str(err.value)
    assert "args.json" in msg and "empty or corrupt" in msg and str(parts) in msg and "\n" not in msg


# --- the same through the CLI, on a real (untrained) checkpoint ----------------------------------

@pytest.fixture(scope="module")
def ck_dir(tmp_path_factory):
    """An untrained Avoiding checkpoint on the point mass (no training needed for these checks)."""
    root = tmp_path_factory.mktemp("ck")
    cfg = build("avoiding", "slfm", 0, TASK.defaults(), overrides=TINY)
    policy = build_policy(cfg, 12, 8)
    checkpoint.save(root, policy, cfg, Normalizer(np.zeros(12), np.ones(12)),
                    Normalizer(np.zeros(8), np.full(8, 0.01)), epoch=1)
    return root


def cli(ck_dir, out, *args):
    return runner.invoke(app, ["intervene", "--checkpoint", str(ck_dir), "--out", str(out), "--no-progress",
                               *map(str, args)])


def test_cli_no_matched_state_then_the_advised_rerun_works(ck_dir, tmp_path):
    # a decision call index past any episode's last call: nothing matches
    single_error(cli(ck_dir, tmp_path, "--states", 1, "--candidates", 1, "--min-prefix-calls", 249),
                 "no matched decision state found")
    assert not list(tmp_path.glob(".intervene-*"))
    result = cli(ck_dir, tmp_path, "--states", 1, "--candidates", 1, "--chunk", 1, "--window", 1,
                 "--entropy-threshold", 0)
    assert result.exit_code == 0, result.output
    table = pd.read_parquet(tmp_path / "avoiding_interventions-slfm-s0.parquet")
    assert table.state_id.nunique() == 1 and not list(tmp_path.glob(".intervene-*"))


def test_cli_refuses_a_locked_parts_folder(ck_dir, tmp_path):
    parts = tmp_path / ".intervene-slfm-s0"
    proc = hold_lock(parts)
    try:
        single_error(cli(ck_dir, tmp_path, "--states", 1, "--candidates", 1), "another slfm intervene is writing",
                     str(parts), "wait for it or use another --out")
    finally:
        proc.kill()
        proc.wait()


def test_cli_corrupt_args_json_is_one_error_line(ck_dir, tmp_path):
    parts = tmp_path / ".intervene-slfm-s0"
    parts.mkdir()
    (parts / "args.json").write_text("")
    single_error(cli(ck_dir, tmp_path, "--states", 1, "--candidates", 1), "args.json", "empty or corrupt")
