"""`slfm` in a process tied to its parent: the kernel kills it when the parent dies.

A sweep job on a cluster node runs its commands this way (`slfm_cli.sweep`), so a worker killed by
SIGKILL leaves no training behind that would race the job's retry on the same run."""

from __future__ import annotations

import ctypes
import os
import signal

from slfm_cli.sweep import PARENT_ENV

PR_SET_PDEATHSIG = 1


def main() -> None:
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if str(os.getppid()) != os.environ.get(PARENT_ENV):  # the parent died before prctl took effect
        os._exit(137)
    from slfm_cli.cli import main as slfm

    slfm()
