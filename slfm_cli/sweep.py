"""Sweeps over methods x seeds: every job runs the ordinary commands in subprocesses.

A job is `slfm train --resume` (finishes an interrupted run, does nothing for a finished one),
then `slfm deploy` and, optionally, `slfm intervene`, each skipped only when its table was made
by exactly this step's inputs: after a step succeeds, `RESULTS/.sweep/TABLE.json` records the
digest of its inputs (the step's command and the checkpoint's model file) and of the table it
wrote, and the table itself records the method's package, version and source digest; a step whose
record, inputs, table or method differ (more epochs, other episodes or protocol settings, a table
replaced since, an upgraded plugin) is rerun and its table replaced. So a sweep's tables are
exactly those the single commands write, and rerunning an unchanged sweep resumes it.

Jobs run on a local process pool by default, in the folders given. On a Ray cluster (`address`,
optional extra `slfm[ray]`), or with an fsspec URL for the runs or results, the folders are storage
(`slfm_cli.storage`): each job copies its run's stored checkpoint and its tables into a scratch folder
on the node that runs it, runs the commands there, pushes every checkpoint training writes back to
storage as it appears and each table (then its record) once its step succeeds. A job whose worker or
node dies is retried by Ray and resumes from the last pushed checkpoint; training repeats bit for bit
from a checkpoint, so its tables equal those of an uninterrupted sweep.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import posixpath
import re
import subprocess
import sys
import tempfile
import threading
import tomllib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from tasks.registry import get_task

from .core.config import ConfigError
from .core.threads import JOBS_ENV
from .storage import RECORDS, Storage, StorageError

_SLFM = [sys.executable, "-c", "from slfm_cli.cli import main; main()"]
# A job's commands on a cluster node: the same, in a process that dies with the job's worker (slfm_cli/tied.py)
_SLFM_TIED = [sys.executable, "-c", "from slfm_cli.tied import main; main()"]
PARENT_ENV = "SLFM_SWEEP_PARENT"  # the pid the tied process checks its parent against


def _join(base: Path | str, name: str) -> Path | str:
    """A folder or file inside `base`: a local Path, or a storage location (path or URL) as text."""
    return base / name if isinstance(base, Path) else posixpath.join(base, name)


@dataclass(frozen=True)
class SweepJob:
    task: str
    method: str
    seed: int
    runs: Path | str  # a local folder, or a storage location (`slfm_cli.storage`) as text
    results: Path | str
    preset: str | None = None
    overrides: tuple[str, ...] = ()  # `--set` items passed to train
    episodes: int = 480  # avoiding: 480 rollouts; pusht: 50 test seeds
    trajectories: bool = True  # avoiding / pusht: also write the per-step table
    intervene_states: int = 0  # 0: no intervention run
    intervene_window: int = 5
    intervene_depths: str | None = None  # None: the band rule; else the depth rule at these depths
    intervene_entropy_threshold: float | None = None  # None: slfm intervene's default
    threads: int = 1
    data: Path | None = None
    # deployment settings varied without retraining (`--vary model.n_steps=...`): the base run deployed with
    # `--steps N` for each N, its table in RESULTS/model.n_steps=N, instead of the base deployment and protocol
    deploy_steps: tuple[int, ...] = ()

    @property
    def run_dir(self) -> Path | str:
        return _join(self.runs, self.tag)

    @property
    def tag(self) -> str:
        return f"{self.method}-s{self.seed}"

    def steps(self) -> list[tuple[list[str], Path | str | None]]:
        """(command, the table whose existence makes it unnecessary) in order."""
        data = ["--data", str(self.data)] if self.data else []
        train = [*_SLFM, "train", "--task", self.task, "--method", self.method, "--seed", str(self.seed),
                 "--out", str(self.run_dir), "--resume", "--no-progress", "--set", f"train.threads={self.threads}",
                 *data]
        if self.preset:
            train += ["--preset", self.preset]
        for item in self.overrides:
            train += ["--set", item]
        rollouts = []
        simulated = get_task(self.task).simulated
        if simulated:
            rollouts = ["--episodes", str(self.episodes)] + ([] if self.trajectories else ["--no-trajectories"])
        name = f"{self.task}_episodes-{self.tag}" if simulated else f"{self.task}_samples-{self.tag}"

        def deploy(folder: Path | str, *extra: str) -> list[str]:  # the argument order is part of the step's record
            return [*_SLFM, "deploy", "--task", self.task, "--checkpoint", str(self.run_dir), "--out", str(folder),
                    "--no-progress", *data, *rollouts, *extra]

        if self.deploy_steps:
            folders = {n: _join(self.results, f"{DEPLOY_ONLY_KEY}={n}") for n in self.deploy_steps}
            return [(train, None)] + [(deploy(folder, "--steps", str(n)), _join(folder, f"{name}-steps{n}.parquet"))
                                      for n, folder in folders.items()]
        out = [(train, None), (deploy(self.results), _join(self.results, f"{name}.parquet"))]
        if self.intervene_states and simulated:
            rule = [] if self.intervene_depths is None else ["--decision", "depth", f"--depths={self.intervene_depths}"]
            if self.intervene_entropy_threshold is not None:
                rule += ["--entropy-threshold", str(self.intervene_entropy_threshold)]
            suffix = "" if self.intervene_depths is None else "-depth"  # as slfm intervene names its table
            out.append(([*_SLFM, "intervene", "--checkpoint", str(self.run_dir), "--out", str(self.results),
                         "--pairs", "all", "--window", str(self.intervene_window), "--states",
                         str(self.intervene_states), *rule, "--no-progress", *data],
                        _join(self.results, f"{self.task}_interventions-{self.tag}{suffix}.parquet")))
        return out


# A varied value names the folders RUNS/KEY=V and RESULTS/KEY=V: one plain path component
FOLDER_VALUE = re.compile(r"-?[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def _canonical_value(key: str, text: str) -> str:
    """A `--vary` value as `--set` reads it (a TOML literal, a bare word as text), written one way:
    `0x0A` and `10` are the same value 10, `0.10` is 0.1. Refused where it cannot name a folder."""
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text
    if isinstance(value, bool):
        canonical = "true" if value else "false"
    elif isinstance(value, int):
        canonical = str(value)
    elif isinstance(value, float):
        canonical = repr(value) if math.isfinite(value) else str(value)
    elif isinstance(value, str):
        canonical = value
    else:
        raise ConfigError(f"--vary {key}: '{text}' is a {type(value).__name__}; a varied value is a number, a "
                          "boolean or a word")
    if not FOLDER_VALUE.fullmatch(canonical) or ".." in canonical:
        raise ConfigError(f"--vary {key}: the value '{text}' cannot name the folders RUNS/{key}=VALUE and "
                          f"RESULTS/{key}=VALUE (a value is letters, digits and . _ + -, at most 64, with no '..' "
                          "and no '/')")
    return canonical


def parse_vary(items: list[str]) -> list[str]:
    """`--vary KEY=V1,V2,...` items -> one `KEY=V` override per value, in order (each a job's one change).

    A key may be varied once; values are read as `--set` reads them and written canonically, so two
    spellings of one value (0.1 and 0.10) are refused as the duplicate they are. Whether the key and
    values are valid is checked by building every job's config before any job runs."""
    out, keys = [], set()
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or "." not in key or not values.strip():
            raise ConfigError(f"--vary expects section.key=V1,V2,..., got '{item}'")
        if not FOLDER_VALUE.fullmatch(key) or ".." in key:
            raise ConfigError(f"--vary: '{key}' is not a config key (section.key)")
        if key in keys:
            raise ConfigError(f"--vary names {key} twice")
        keys.add(key)
        parts = [v.strip() for v in values.split(",")]
        if any(not v for v in parts):
            raise ConfigError(f"--vary {key}: values must be distinct and non-empty, got '{values}'")
        seen: dict[str, str] = {}
        for text in parts:
            canonical = _canonical_value(key, text)
            if canonical in seen:
                same = (f"'{text}' is given twice" if seen[canonical] == text
                        else f"'{seen[canonical]}' and '{text}' are both {canonical}")
                raise ConfigError(f"--vary {key}: values must be distinct, but {same}")
            seen[canonical] = text
        out += [f"{key}={v}" for v in seen]
    return out


# The one varied key that is a deployment setting: its values deploy the base run (no retraining)
DEPLOY_ONLY_KEY = "model.n_steps"


def _file_digest(path: Path) -> str | None:
    if not path.is_file():
        return None
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def step_inputs(cmd: list[str], run_dir: Path) -> str:
    """The digest of what a step's table depends on: its arguments (not the interpreter that runs
    them) and the bytes of the checkpoint it reads."""
    from .core.checkpoint import MODEL_FILE

    key = {"args": cmd[len(_SLFM):], "checkpoint": _file_digest(Path(run_dir) / MODEL_FILE)}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def _record_path(table: Path) -> Path:
    return table.parent / RECORDS / f"{table.name}.json"


def is_current(table: Path, inputs: str, method: str | None = None) -> bool:
    """Whether `table` exists and is the one a step of these inputs wrote; with `method`, also by the
    method's code installed now (the package, version and source digest the table records)."""
    try:
        record = json.loads(_record_path(table).read_text())
    except (OSError, ValueError):
        return False
    made = _file_digest(table)
    if not (isinstance(record, dict) and made is not None and record.get("inputs") == inputs
            and record.get("table_sha256") == made):
        return False
    if method is None:
        return True
    from .core.methods import method_source
    from .core.tables import TableError, read_table_meta

    try:
        return read_table_meta(table).get("method_source") == method_source(method)
    except (TableError, ConfigError):
        return False


def _write_record(table: Path, inputs: str) -> None:
    path = _record_path(table)
    path.parent.mkdir(exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump({"inputs": inputs, "table_sha256": _file_digest(table)}, fh)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def run_job(job: SweepJob) -> list[int]:
    """Exit codes of the job's commands (0 for a skipped one), run in its own folders; stops at the first
    failure."""
    codes = []
    for cmd, table in job.steps():
        inputs = step_inputs(cmd, job.run_dir) if table is not None else None
        if table is not None and is_current(table, inputs, job.method):
            codes.append(0)
            continue
        codes.append(subprocess.run(cmd, check=False).returncode)
        if codes[-1] != 0:
            break
        if table is not None and table.is_file():
            _write_record(table, inputs)
    return codes


# --- jobs on storage (a cluster's, or a URL) ----------------------------------------------------------

SYNC_SECONDS = 0.2  # how often a training job looks for a new checkpoint to push


def _checkpoint_files() -> tuple[str, ...]:
    from .core.checkpoint import LOG_FILE, MODEL_FILE, TRAIN_STATE_FILE

    return (TRAIN_STATE_FILE, LOG_FILE, MODEL_FILE)  # the order `checkpoint.save` moves them in: model last


def _snapshot(run_dir: Path, into: Path) -> bool:
    """Hard-link the run folder's checkpoint files into `into`, only when they are one complete checkpoint
    (no commit under way before or after, the same files before and after); False otherwise."""
    from .core.checkpoint import COMMIT_DIR

    names = _checkpoint_files()

    def state():
        return [(os.stat(run_dir / n).st_ino if (run_dir / n).is_file() else None) for n in names]

    before = state()
    if (run_dir / COMMIT_DIR).exists() or before[-1] is None:
        return False
    into.mkdir(parents=True, exist_ok=True)
    for name in names:
        (into / name).unlink(missing_ok=True)
        if (run_dir / name).is_file():
            try:
                os.link(run_dir / name, into / name)
            except FileNotFoundError:
                return False
    return not (run_dir / COMMIT_DIR).exists() and state() == before


class _CheckpointPusher(threading.Thread):
    """Pushes each new checkpoint of a training run to its stored run folder while it trains."""

    def __init__(self, run_dir: Path, remote: Storage, scratch: Path):
        super().__init__(daemon=True)
        self.run_dir, self.remote, self.scratch = run_dir, remote, scratch
        self.stop = threading.Event()
        self.pushed: tuple | None = self._model_state()
        self.error: BaseException | None = None

    def _model_state(self):
        from .core.checkpoint import MODEL_FILE

        try:
            st = os.stat(self.run_dir / MODEL_FILE)
        except FileNotFoundError:
            return None
        return st.st_ino, st.st_mtime_ns, st.st_size

    def push_new(self) -> None:
        state = self._model_state()
        if state is None or state == self.pushed:
            return
        snapshot = self.scratch / "snapshot"
        if _snapshot(self.run_dir, snapshot):
            from .storage import push_checkpoint

            push_checkpoint(snapshot, self.remote, _checkpoint_files())
            self.pushed = state

    def run(self) -> None:
        try:
            while not self.stop.wait(SYNC_SECONDS):
                self.push_new()
        except BaseException as exc:  # reported by the job once training ends
            self.error = exc


def _run_tied(cmd: list[str]) -> int:
    tied = [*_SLFM_TIED, *cmd[len(_SLFM):]]
    return subprocess.run(tied, check=False, env={**os.environ, PARENT_ENV: str(os.getpid())}).returncode


def _job_tables(remote: Storage, tag: str) -> list[str]:
    """The stored tables (and their records) a job of this tag writes: names ending -TAG or -TAG-...."""
    pattern = re.compile(rf"[^/]*-{re.escape(tag)}(-[^/]*)?\.parquet(\.json)?")
    return [name for name in remote.files() if pattern.fullmatch(posixpath.basename(name))
            and all(not part.startswith(".") or part == RECORDS for part in name.split("/")[:-1])]


def _local_files(folder: Path) -> dict[str, str]:
    """Every file of a local results folder (not a temporary or staging one) and its digest."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        parts = rel.split("/")
        if path.is_file() and not parts[-1].startswith(".") and all(not p.startswith(".") or p == RECORDS
                                                                    for p in parts[:-1]):
            out[rel] = _file_digest(path)
    return out


def _push_tables(local: Path, remote: Storage, known: dict[str, str]) -> dict[str, str]:
    """Publish the tables a step wrote or changed, then their records (a record never names a table not
    yet stored), and remove the stored ones the step removed; returns the folder's files now."""
    now = _local_files(local)
    changed = [name for name, digest in now.items() if known.get(name) != digest]
    for name in sorted(changed, key=lambda n: n.split("/")[-2:-1] == [RECORDS]):
        remote.upload(local / name, name)
    for name in known.keys() - now.keys():
        remote.remove(name)
    return now


def run_stored_job(job: SweepJob) -> list[int]:
    """`run_job` for a job whose folders are storage: the run's stored checkpoint and the job's tables are
    copied into a scratch folder, the commands run there, checkpoints are pushed as training writes
    them and tables once their step succeeds (see the module docstring)."""
    from .storage import pull_checkpoint

    runs, results = Storage(str(job.runs)), Storage(str(job.results))
    remote_run = runs.join(job.tag)
    with tempfile.TemporaryDirectory(prefix="slfm-job-") as tmp:
        scratch = Path(tmp)
        local = dataclasses.replace(job, runs=scratch / "runs", results=scratch / "results")
        Path(local.run_dir).mkdir(parents=True)
        local.results.mkdir()
        pull_checkpoint(remote_run, Path(local.run_dir), _checkpoint_files())
        for name in _job_tables(results, job.tag):
            results.download(name, local.results / name)
        known = _local_files(local.results)
        codes = []
        for (cmd, table), (logical, _) in zip(local.steps(), job.steps(), strict=True):
            if table is None:  # training: every checkpoint it writes is pushed as it appears
                pusher = _CheckpointPusher(Path(local.run_dir), remote_run, scratch)
                pusher.start()
                try:
                    codes.append(_run_tied(cmd))
                finally:
                    pusher.stop.set()
                    pusher.join()
                if pusher.error is not None:
                    raise pusher.error
                pusher.push_new()
            else:
                inputs = step_inputs(logical, local.run_dir)  # the stored locations, not the scratch copy
                if is_current(table, inputs, job.method):
                    codes.append(0)
                    continue
                codes.append(_run_tied(cmd))
                if codes[-1] == 0 and table.is_file():
                    _write_record(table, inputs)
                known = _push_tables(local.results, results, known)
            if codes[-1] != 0:
                break
    return codes


# --- where the jobs run ---------------------------------------------------------------------------------

MAX_RETRIES = 3  # Ray reruns a job whose worker or node died this often (it resumes from storage)


def connect(address: str):
    """`ray` connected to the cluster at `address`; a ConfigError line when Ray is missing or no cluster
    answers there."""
    try:
        import ray
    except ImportError:
        raise ConfigError("slfm sweep --address runs on Ray, which is not installed: pip install 'slfm[ray]'") from None
    try:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=True, logging_level="ERROR")
    except Exception as exc:  # ConnectionError, an authentication error, a malformed address ...
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"--address {address}: no Ray cluster to connect to ({type(exc).__name__}: {text}); "
                          "start one with `ray start --head` (docs/sweeps.md)") from None
    return ray


def _sees(location: str, marker: str) -> str | None:
    """On a node: None when the marker is in the stored folder, else what the node sees instead."""
    try:
        return None if Storage(location).exists(marker) else "the marker file is not there"
    except Exception as exc:  # no credentials, no route to the store, no such mount ...
        return f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}"


def check_nodes_see(ray, locations: list[str]) -> None:
    """On a cluster of more than one node, refuse storage some node does not see: a marker file is
    written into each folder by the driver and looked for by a task pinned to every node."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if len(nodes) < 2:
        return
    marker = f".slfm-sweep-marker-{os.getpid()}-{os.urandom(8).hex()}"
    stores = [Storage(loc) for loc in locations]
    for store in stores:
        store.write_bytes(marker, b"written by the sweep's driver; every node must see it\n")
    try:
        probe = ray.remote(num_cpus=0, max_retries=0)(_sees)
        refs = {(loc, n["NodeManagerAddress"], n["NodeID"]): probe.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote(loc, marker)
            for loc in locations for n in nodes}
        for (loc, ip, node_id), ref in refs.items():
            seen = ray.get(ref)
            if seen is not None:
                raise StorageError(f"storage {loc} is not shared: node {ip} ({node_id[:12]}) does not see what the "
                                   f"driver wrote there ({seen}); give --runs and --results a shared filesystem "
                                   "path or an object store URI (docs/sweeps.md)")
    finally:
        for store in stores:
            store.remove(marker)


def _share_cores(workers: int) -> None:
    """In each pool worker: its commands divide the cores among the pool's workers (slfm_cli.core.threads)."""
    os.environ[JOBS_ENV] = str(workers)


def sweep(jobs: list[SweepJob], workers: int = 2, address: str | None = None,
          cpus_per_job: float = 1.0) -> dict[str, list[int]]:
    """Run every job; returns each job's exit codes keyed by its run folder.

    Locally, `workers` jobs at a time on a process pool; with `address`, as Ray tasks there. Jobs whose
    folders are storage locations (text, not Paths) run through storage (`run_stored_job`)."""
    stored = any(not isinstance(job.runs, Path) or not isinstance(job.results, Path) for job in jobs)
    target = run_stored_job if stored or address is not None else run_job
    if address is None:
        with ProcessPoolExecutor(max_workers=workers, initializer=_share_cores, initargs=(workers,)) as pool:
            futures = {str(job.run_dir): pool.submit(target, job) for job in jobs}
            return {name: f.result() for name, f in futures.items()}
    ray = connect(address)
    check_nodes_see(ray, sorted({str(loc) for job in jobs for loc in (job.runs, job.results)}))
    remote = ray.remote(num_cpus=cpus_per_job, max_retries=MAX_RETRIES, retry_exceptions=False)(run_stored_job)
    refs = {str(job.run_dir): remote.remote(job) for job in jobs}
    out = {}
    for name, ref in refs.items():
        try:
            out[name] = ray.get(ref)
        except ray.exceptions.RayError as exc:  # the job raised, or its worker died more than MAX_RETRIES times
            cause = getattr(exc, "cause", None) or exc
            text = str(cause).strip().splitlines()
            raise StorageError(f"job {name} failed on the cluster: {type(cause).__name__}"
                               + (f": {text[-1]}" if text else "")) from None
    return out
