"""Sweeps over methods x seeds: every job runs the ordinary commands in subprocesses.

A job is `slfm train --resume` (finishes an interrupted run, does nothing for a finished one),
then `slfm deploy` and, optionally, `slfm intervene`, each skipped only when its table was made
by exactly this step's inputs: after a step succeeds, `RESULTS/.sweep/TABLE.json` records the
digest of its inputs (the step's command and the checkpoint's model file) and of the table it
wrote; a step whose record, inputs or table differ (more epochs, other episodes or protocol
settings, a table replaced since) is rerun and its table replaced. So a sweep's tables are
exactly those the single commands write, and rerunning an unchanged sweep resumes it. Jobs run
on a local process pool by default, or as Ray tasks on the cluster `address` names (optional
extra `slfm[ray]`).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from tasks.registry import get_task

from .core.config import ConfigError

_SLFM = [sys.executable, "-c", "from slfm_cli.cli import main; main()"]


@dataclass(frozen=True)
class SweepJob:
    task: str
    method: str
    seed: int
    runs: Path
    results: Path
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
    def run_dir(self) -> Path:
        return self.runs / f"{self.method}-s{self.seed}"

    @property
    def tag(self) -> str:
        return f"{self.method}-s{self.seed}"

    def steps(self) -> list[tuple[list[str], Path | None]]:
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

        def deploy(folder: Path, *extra: str) -> list[str]:  # the argument order is part of the step's record
            return [*_SLFM, "deploy", "--task", self.task, "--checkpoint", str(self.run_dir), "--out", str(folder),
                    "--no-progress", *data, *rollouts, *extra]

        if self.deploy_steps:
            folders = {n: self.results / f"{DEPLOY_ONLY_KEY}={n}" for n in self.deploy_steps}
            return [(train, None)] + [(deploy(folder, "--steps", str(n)), folder / f"{name}-steps{n}.parquet")
                                      for n, folder in folders.items()]
        out = [(train, None), (deploy(self.results), self.results / f"{name}.parquet")]
        if self.intervene_states and simulated:
            rule = [] if self.intervene_depths is None else ["--decision", "depth", f"--depths={self.intervene_depths}"]
            if self.intervene_entropy_threshold is not None:
                rule += ["--entropy-threshold", str(self.intervene_entropy_threshold)]
            suffix = "" if self.intervene_depths is None else "-depth"  # as slfm intervene names its table
            out.append(([*_SLFM, "intervene", "--checkpoint", str(self.run_dir), "--out", str(self.results),
                         "--pairs", "all", "--window", str(self.intervene_window), "--states",
                         str(self.intervene_states), *rule, "--no-progress", *data],
                        self.results / f"{self.task}_interventions-{self.tag}{suffix}.parquet"))
        return out


def parse_vary(items: list[str]) -> list[str]:
    """`--vary KEY=V1,V2,...` items -> one `KEY=V` override per value, in order (each a job's one change).

    A key may be varied once; values are read as `--set` reads them. Whether the key and values are
    valid is checked by building every job's config before any job runs."""
    out, keys = [], set()
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or "." not in key or not values.strip():
            raise ConfigError(f"--vary expects section.key=V1,V2,..., got '{item}'")
        if key in keys:
            raise ConfigError(f"--vary names {key} twice")
        keys.add(key)
        parts = [v.strip() for v in values.split(",")]
        if any(not v for v in parts) or len(set(parts)) != len(parts):
            raise ConfigError(f"--vary {key}: values must be distinct and non-empty, got '{values}'")
        out += [f"{key}={v}" for v in parts]
    return out


# The one varied key that is a deployment setting: its values deploy the base run (no retraining)
DEPLOY_ONLY_KEY = "model.n_steps"

RECORDS = ".sweep"  # inside the results folder: what made each table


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

    key = {"args": cmd[len(_SLFM):], "checkpoint": _file_digest(run_dir / MODEL_FILE)}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def _record_path(table: Path) -> Path:
    return table.parent / RECORDS / f"{table.name}.json"


def is_current(table: Path, inputs: str) -> bool:
    """Whether `table` exists and is the one a step of these inputs wrote."""
    try:
        record = json.loads(_record_path(table).read_text())
    except (OSError, ValueError):
        return False
    made = _file_digest(table)
    return isinstance(record, dict) and made is not None and record.get("inputs") == inputs \
        and record.get("table_sha256") == made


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
    """Exit codes of the job's commands (0 for a skipped one); stops at the first failure."""
    codes = []
    for cmd, table in job.steps():
        inputs = step_inputs(cmd, job.run_dir) if table is not None else None
        if table is not None and is_current(table, inputs):
            codes.append(0)
            continue
        codes.append(subprocess.run(cmd, check=False).returncode)
        if codes[-1] != 0:
            break
        if table is not None and table.is_file():
            _write_record(table, inputs)
    return codes


def sweep(jobs: list[SweepJob], workers: int = 2, address: str | None = None,
          cpus_per_job: float = 1.0) -> dict[str, list[int]]:
    """Run every job; returns each job's exit codes keyed by its run folder.

    Locally, `workers` jobs at a time on a process pool; with `address`, as Ray tasks there.
    """
    if address is None:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {str(job.run_dir): pool.submit(run_job, job) for job in jobs}
            return {name: f.result() for name, f in futures.items()}
    try:
        import ray
    except ImportError:
        raise ConfigError("slfm sweep --address runs on Ray, which is not installed: pip install 'slfm[ray]'") from None
    ray.init(address=address, include_dashboard=False, ignore_reinit_error=True, log_to_driver=True)
    remote = ray.remote(num_cpus=cpus_per_job)(run_job)
    refs = {str(job.run_dir): remote.remote(job) for job in jobs}
    return {name: ray.get(ref) for name, ref in refs.items()}
