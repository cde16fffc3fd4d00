"""Where a result came from: git commit, package versions and the machine.

The machine matters: CPU kernels are chosen by instruction set (torch's dispatch level), so a
training run repeats bit for bit on one kind of CPU but not across kinds (measured: SL-FM seed 0
retrained on an AVX2 AMD EPYC deploys to 0.877 success against 0.856 from the Sapphire Rapids
machine that made the committed table; a given checkpoint's rollouts are unaffected by thread
count and batch composition)."""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("slfm", "torch", "numpy", "mujoco", "dm-control", "gym-pusht", "pymunk", "pandas", "pyarrow")
# The packages a benchmark number depends on (simulators and the network library), pinned exactly in
# pyproject.toml; the report names the row whose tables were made with other versions of them.
PINNED = ("torch", "mujoco", "dm-control", "gym-pusht", "pymunk")


ROOT = Path(__file__).resolve().parents[2]


@functools.cache
def git_commit(root: Path = ROOT) -> str:
    """HEAD of the checkout, with "-dirty" when tracked files outside results/ differ from it
    (result tables being rewritten by the very run that is stamping them do not count)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)results"], cwd=root, capture_output=True, text=True,
                               timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.cache
def versions() -> dict[str, str]:
    found = {}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


@functools.cache
def machine() -> dict[str, str]:
    """The CPU model and the instruction-set level torch's CPU kernels dispatch on."""
    import torch

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    return {"cpu": model, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def stamp() -> dict[str, object]:
    return {"commit": git_commit(), "versions": versions(), "machine": machine()}
