"""How many intra-op threads torch runs a job's network on.

torch's default is one thread per core of the machine. On two idle cores that is about 1.7 times faster
than one thread for slfm's networks, but beside one other CPU-bound job it is 1.6 to 2.6 times slower:
the threads are descheduled at every barrier of every layer (BENCHMARKS.md, "Threads and a busy
machine"), and a sweep of two workers on two cores runs four threads. The thread count can also change
the last bits of a parallel reduction, so a run trained on one thread gives the same numbers on a
machine of any core count and load. So: a network below SMALL_NETWORK_WEIGHTS weights (every MLP of the
presets) runs on one thread; a larger one (Diffusion Policy's U-Net), whose training is impractical on
one, on its share of the cores available to the process (its CPU affinity and cgroup quota) divided among
the jobs started together (`SLFM_JOBS`, set by `slfm sweep` for its workers), and never more than
`OMP_NUM_THREADS` where a scheduler (Ray sets it to a task's CPUs) or the user set it. `train.threads`
set to a number overrides all of these.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

SMALL_NETWORK_WEIGHTS = 4_000_000  # the presets' MLPs have 0.1 to 1.5 million; the U-Net at width 256, 66 million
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
