"""Where a result came from: git commit and package versions."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("slfm", "torch", "numpy", "mujoco", "pandas", "pyarrow")


ROOT = Path(__file__).resolve().parent.parent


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


def stamp() -> dict[str, object]:
    return {"commit": git_commit(), "versions": versions()}
