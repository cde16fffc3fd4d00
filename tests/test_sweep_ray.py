"""`slfm sweep --address`: jobs as Ray tasks on a real two-node cluster (tests/ray_cluster.py: a head and a
second node started by `ray start` from folders of their own, token authentication, loopback only), with
runs and results on storage the nodes share; tables equal to the same sweep on the local pool, also when a
worker is killed mid-training (Ray retries the job, which resumes from the last stored checkpoint)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from cli_errors import single_error
from ray_cluster import LoopbackCluster, NamespaceUnavailable
from typer.testing import CliRunner

from slfm_cli import sweep as sweep_mod
from slfm_cli.cli import app
from slfm_cli.core.tables import read_table
from slfm_cli.storage import Storage, StorageError

pytest.importorskip("ray", reason="the Ray extra (scripts/setup.sh installs it)")

runner = CliRunner()
EPOCHS = 20
SWEEP = ["sweep", "--task", "crossing", "--methods", "fm", "--seeds", "917,918", "--set", f"train.epochs={EPOCHS}",
         "--set", "train.checkpoint_every=1", "--set", "model.width=64", "--set", "data.n_samples=2048",
         "--set", "train.batch_size=256", "--no-report"]
SLFM = [sys.executable, "-c", "from slfm_cli.cli import main; main()"]


def tables(folder: Path) -> dict[str, tuple[pd.DataFrame, dict]]:
    return {p.name: read_table(p) for p in sorted(folder.glob("*.parquet"))}


def weights(run: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(run / "model.safetensors"))


def stored_checkpoint(run: Path) -> dict | None:
    """The model metadata of a stored run (epoch, run identity), or None before its first checkpoint."""
    from safetensors import safe_open

    try:
        with safe_open(str(run / "model.safetensors"), framework="pt") as fh:
            return json.loads(fh.metadata()["slfm"])
    except (OSError, KeyError, ValueError):
        return None


def assert_same_sweep(local_results: Path, local_runs: Path, results: Path, runs: Path) -> None:
    expected, got = tables(local_results), tables(results)
    assert sorted(got) == sorted(expected) == ["crossing_paths-fm-s917.parquet", "crossing_paths-fm-s918.parquet",
                                               "crossing_samples-fm-s917.parquet", "crossing_samples-fm-s918.parquet"]
    for name, (df, meta) in expected.items():
        pd.testing.assert_frame_equal(got[name][0], df, check_exact=True)
        assert got[name][1]["config"] == meta["config"]
        assert got[name][1]["method_source"] == meta["method_source"]
    for seed in (917, 918):
        mine, theirs = weights(local_runs / f"fm-s{seed}"), weights(runs / f"fm-s{seed}")
        assert mine.keys() == theirs.keys() and all((mine[k] == theirs[k]).all() for k in mine)


# --- no cluster, unshared storage: one error line before any job --------------------------------------

def test_address_auto_without_a_cluster_is_one_error_line(tmp_path, monkeypatch):
    # (first in this file: the cluster below is not started yet)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    result = runner.invoke(app, [*SWEEP, "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "res"),
                                 "--address", "auto"])
    single_error(result, "--address auto: no Ray cluster to connect to", "ConnectionError")
    assert not (tmp_path / "runs" / "fm-s917").exists()


class _Ref:
    def __init__(self, value):
        self.value = value


class _TwoNodeRay:
    """Two live nodes; the second does not see the driver's folders (a plain path on one machine's disk)."""

    def nodes(self):
        return [{"Alive": True, "NodeID": "a" * 56, "NodeManagerAddress": "10.0.0.1"},
                {"Alive": True, "NodeID": "b" * 56, "NodeManagerAddress": "10.0.0.2"}]

    def remote(self, **_):
        ray = self

        class Task:
            def options(self, scheduling_strategy):
                node = scheduling_strategy.node_id

                class Bound:
                    def remote(self, location, marker):
                        return _Ref(None if node == "a" * 56 else "the marker file is not there")
                return Bound()
        del ray
        return lambda fn: Task()

    def get(self, ref):
        return ref.value


def test_storage_a_node_does_not_see_is_refused_before_any_job(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep_mod, "connect", lambda address: _TwoNodeRay())
    monkeypatch.setattr(sweep_mod, "run_stored_job", lambda job: pytest.fail("a job ran"))
    line = single_error(runner.invoke(app, [*SWEEP, "--runs", str(tmp_path / "runs"), "--results",
                                            str(tmp_path / "res"), "--address", "10.0.0.1:6379"]),
                        "is not shared: node 10.0.0.2", "does not see what the driver wrote there")
    assert f"storage {tmp_path / 'res'} is not shared" in line  # the first folder checked
    for folder in ("runs", "res"):  # the markers are cleaned up, and no job ran
        assert [p.name for p in (tmp_path / folder).iterdir()] == []
    with pytest.raises(StorageError):
        sweep_mod.check_nodes_see(_TwoNodeRay(), [str(tmp_path / "res")])


# --- the real cluster ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cluster():
    ray_cluster = LoopbackCluster()
    try:
        ray_cluster.start()
    except NamespaceUnavailable as exc:
        ray_cluster.stop()
        if os.environ.get("CI"):  # CI runs as root: the acceptance test must run there
            pytest.fail(str(exc))
        pytest.skip(str(exc))
    except BaseException:
        ray_cluster.stop()
        raise
    yield ray_cluster
    ray_cluster.stop()


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The same sweep on the local pool: what every cluster sweep must reproduce."""
    root = tmp_path_factory.mktemp("local")
    result = runner.invoke(app, [*SWEEP, "--runs", str(root / "runs"), "--results", str(root / "res"),
                                 "--workers", "1"])
    assert result.exit_code == 0, result.output
    return root / "runs", root / "res"


def driver(cluster: LoopbackCluster, folder: Path, *args: str):
    folder.mkdir(exist_ok=True)
    return cluster.popen([*SLFM, *SWEEP, "--address", cluster.address, *args], folder, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)


def finish(proc, timeout: float = 300):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"{out[-3000:]}\n{err[-3000:]}"
    return out, err


def test_the_cluster_is_two_nodes_on_loopback_only(cluster):
    with open(f"/proc/{cluster.holder.pid}/net/dev") as fh:
        interfaces = [line.split(":")[0].strip() for line in fh.read().splitlines()[2:]]
    assert interfaces == ["lo"]  # nothing else to listen on or send to
    listening = cluster.listening()
    assert listening and all(addr.split(":")[0] in ("0100007F", "00000000", "00000000000000000000000000000000",
                                                    "00000000000000000000000001000000",
                                                    "0000000000000000FFFF00000100007F") for addr in listening)
    assert (cluster.root / "head").is_dir() and (cluster.root / "node").is_dir()


def test_a_sweep_on_the_cluster_with_object_store_storage_equals_the_local_pool(cluster, local_sweep, tmp_path):
    # fsspec's file:// filesystem stands in for an object store: every process of the machine sees it (an
    # in-memory one would live in the driver alone), and storage.py uses on it only what a bucket offers
    store = tmp_path / "bucket"
    out, _ = finish(driver(cluster, tmp_path / "driver", "--runs", f"file://{store}/runs", "--results",
                           f"file://{store}/res"))
    assert "fm-s917: ok" in out and "fm-s918: ok" in out
    assert_same_sweep(local_sweep[1], local_sweep[0], store / "res", store / "runs")
    for folder in ("head", "node", "driver"):  # nothing landed in a node's or the driver's own folder
        assert not list((cluster.root / folder if folder != "driver" else tmp_path / "driver").rglob("*.parquet"))
    # rerunning it redoes nothing: the skip records live on the storage too
    stamp = {p: p.stat().st_mtime_ns for p in (store / "res").glob("*.parquet")}
    finish(driver(cluster, tmp_path / "driver", "--runs", f"file://{store}/runs", "--results", f"file://{store}/res"))
    assert {p: p.stat().st_mtime_ns for p in (store / "res").glob("*.parquet")} == stamp


def test_relative_folders_are_the_drivers_and_a_path_every_node_sees_is_accepted(cluster, local_sweep, tmp_path):
    folder = tmp_path / "driver"
    finish(driver(cluster, folder, "--runs", "runs", "--results", "results", "--seeds", "918"))
    for name in ("crossing_paths-fm-s918.parquet", "crossing_samples-fm-s918.parquet"):
        pd.testing.assert_frame_equal(read_table(folder / "results" / name)[0],
                                      read_table(local_sweep[1] / name)[0], check_exact=True)
    assert not (cluster.root / "head" / "runs").exists() and not (cluster.root / "head" / "results").exists()
    assert not [p for p in (folder / "runs").iterdir() if p.name.startswith(".slfm-sweep-marker")]


def _worker_training(method_tag: str) -> int | None:
    """The pid of the Ray worker whose job trains `method_tag` (the parent of its tied `slfm train`)."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            status = Path(f"/proc/{entry}/status").read_text()
        except OSError:
            continue
        if b"from slfm_cli.tied import main; main()" in cmd and b"train" in cmd and \
                any(arg.endswith(method_tag.encode()) for arg in cmd):
            return int(next(line.split()[1] for line in status.splitlines() if line.startswith("PPid:")))
    return None


def test_a_worker_killed_mid_training_is_retried_and_resumes_to_the_same_tables(cluster, local_sweep, tmp_path):
    store = tmp_path / "bucket"
    proc = driver(cluster, tmp_path / "driver", "--runs", f"file://{store}/runs", "--results", f"file://{store}/res")
    run = store / "runs" / "fm-s917"
    killed = None
    deadline = time.monotonic() + 240
    while killed is None and time.monotonic() < deadline and proc.poll() is None:
        meta = stored_checkpoint(run)
        if meta is not None and meta["epoch"] >= 2:
            worker = _worker_training("fm-s917")
            if worker is not None:
                os.kill(worker, signal.SIGKILL)
                killed = meta
        time.sleep(0.05)
    assert killed is not None, "the worker could not be killed mid-training"
    assert killed["epoch"] < EPOCHS  # it died mid-training
    finish(proc)
    final = stored_checkpoint(run)
    assert final["epoch"] == EPOCHS
    assert final["run_id"] == killed["run_id"]  # the retry resumed the stored run (a fresh one has a new id)
    assert_same_sweep(local_sweep[1], local_sweep[0], store / "res", store / "runs")
    left = [f for f in Storage(f"file://{store}").files() if ".checkpoint-upload" in f or f.endswith(".tmp")]
    assert not left  # the killed job's half-pushed checkpoint was finished or discarded
