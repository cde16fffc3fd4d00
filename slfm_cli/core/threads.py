"""How many intra-op threads torch runs a job's network on.

torch's default is one thread per core of the machine. That is slowest exactly where slfm runs most: its
networks are small (a residual MLP of about a million weights, a batch of 256 or 480 rows), so the
threads' work per layer is short and they spend it waiting on each other; with another CPU-bound job on
the cores they are descheduled at every barrier (BENCHMARKS.md, "Threads and a busy machine": 15 times
slower with two threads than with one on two busy cores). So: a network below SMALL_NETWORK_WEIGHTS
weights runs on one thread; a larger one on its share of the cores available to the process (its CPU
affinity and cgroup quota), divided among the jobs started together (`SLFM_JOBS`, set by `slfm sweep`
for its workers), and never more than `OMP_NUM_THREADS` where a scheduler (Ray sets it to a task's CPUs)
or the user set it. `train.threads` set to a number overrides all of these. The thread count changes no result
of a job kept to one count; it is recorded with the config.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

SMALL_NETWORK_WEIGHTS = 4_000_000  # measured: below this one thread is fastest on 2 cores, idle or busy
JOBS_ENV = "SLFM_JOBS"  # how many jobs share the cores (slfm sweep sets it for its workers)


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup v2 CPU quota where one is set."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, math.floor(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, cores)


def jobs_sharing() -> int:
    """Jobs started together on these cores (`SLFM_JOBS`; 1 where unset or not a number)."""
    try:
        return max(1, int(os.environ.get(JOBS_ENV, "1")))
    except ValueError:
        return 1


def choose_threads(requested: int, n_weights: int) -> int:
    """`requested` where it is a number; else one thread for a small network, its share of the cores for a
    larger one."""
    if requested:
        return requested
    if n_weights < SMALL_NETWORK_WEIGHTS:
        return 1
    share = max(1, available_cores() // jobs_sharing())
    try:
        return max(1, min(share, int(os.environ.get("OMP_NUM_THREADS", share))))
    except ValueError:
        return share


def use_threads(requested: int, module) -> int:
    """Set torch's intra-op threads for `module` (a torch.nn.Module) and return the count."""
    import torch

    threads = choose_threads(requested, sum(p.numel() for p in module.parameters()))
    torch.set_num_threads(threads)
    return threads
