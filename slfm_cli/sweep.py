"""Sweeps over methods x seeds on Ray (optional extra: `pip install 'slfm[ray]'`).

Each (method, seed) job runs the ordinary commands — `slfm train`, `slfm deploy`, optionally
`slfm intervene` — in a subprocess on whatever Ray cluster `address` names (a local one by
default), so a sweep's tables are exactly those the single commands would write.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from .config import ConfigError

_SLFM = [sys.executable, "-c", "from slfm_cli.cli import main; main()"]


@dataclass(frozen=True)
class SweepJob:
    task: str
    method: str
    seed: int
    runs: Path
    results: Path
    preset: str | None = None
    episodes: int = 480
    intervene_states: int = 0  # 0: no intervention run
    threads: int = 1

    @property
    def run_dir(self) -> Path:
        return self.runs / f"{self.method}-s{self.seed}"

    def commands(self) -> list[list[str]]:
        train = [*_SLFM, "train", "--task", self.task, "--method", self.method, "--seed", str(self.seed),
                 "--out", str(self.run_dir), "--resume", "--no-progress", "--set", f"train.threads={self.threads}"]
        if self.preset:
            train += ["--preset", self.preset]
        deploy = [*_SLFM, "deploy", "--task", self.task, "--checkpoint", str(self.run_dir), "--out",
                  str(self.results), "--no-progress"]
        if self.task == "avoiding":
            deploy += ["--episodes", str(self.episodes)]
        cmds = [train, deploy]
        if self.intervene_states and self.task == "avoiding":
            cmds.append([*_SLFM, "intervene", "--checkpoint", str(self.run_dir), "--out", str(self.results),
                         "--pairs", "all", "--window", "5", "--states", str(self.intervene_states),
                         "--no-progress"])
        return cmds


def _run(commands: list[list[str]]) -> list[int]:
    codes = []
    for cmd in commands:
        codes.append(subprocess.run(cmd, check=False).returncode)
        if codes[-1] != 0:
            break
    return codes


def sweep(jobs: list[SweepJob], address: str | None = None, cpus_per_job: float = 1.0) -> dict[str, list[int]]:
    """Run every job on Ray; returns the exit codes of each job's commands, keyed by its run folder."""
    try:
        import ray
    except ImportError:
        raise ConfigError("slfm sweep runs on Ray, which is not installed: pip install 'slfm[ray]'") from None
    ray.init(address=address or None, include_dashboard=False, ignore_reinit_error=True,
             log_to_driver=True)
    remote = ray.remote(num_cpus=cpus_per_job)(_run)
    refs = {str(job.run_dir): remote.remote(job.commands()) for job in jobs}
    return {name: ray.get(ref) for name, ref in refs.items()}
