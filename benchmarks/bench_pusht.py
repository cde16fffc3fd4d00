"""PushT evaluation cost: a 50-seed deployment batched vs one episode at a time, and what a
2-process split across the cores could at most gain.

1. Batched (the `slfm deploy` path): all episodes advance together, one batched policy call per
   chunk boundary; split into policy, environment (pymunk + coverage) and the rest.
2. One episode at a time: the same rows (checked equal), one policy call per episode and boundary.
3. Two processes, each deploying half of the episodes batched, run at once: the upper bound of
   stepping pymunk in a process pool over 2 cores (it parallelises the policy as well).

Run: python -m benchmarks.bench_pusht --checkpoint RUN_DIR [--episodes 50] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from protocols.deploy import deploy
from slfm_cli.core import checkpoint
from tasks.pusht_task import PushTTask


def _half(args: tuple[str, int, int, int]) -> float:
    path, seed, first_seed, n = args
    import torch

    torch.set_num_threads(1)
    ck = checkpoint.load(path, expect_task="pusht")
    task = PushTTask()
    t0 = time.perf_counter()
    deploy(ck, task, task.evaluation(ck.cfg, {"first_seed": first_seed}, None), seed, n, progress=False,
           keep_trajectories=False)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    ck = checkpoint.load(args.checkpoint, expect_task="pusht")
    batched, single, split = [], [], []
    for _ in range(args.repeats):
        task = PushTTask()
        evaluation = task.evaluation(ck.cfg, {}, None)
        rows_b, _, timing_b = deploy(ck, task, evaluation, args.seed, args.episodes, progress=False,
                                     keep_trajectories=False)
        rows_s, _, timing_s = deploy(ck, task, evaluation, args.seed, args.episodes, progress=False,
                                     keep_trajectories=False, batch=False)
        columns = ["max_coverage", "success", "steps", "first_contact_side"]
        assert rows_b[columns].equals(rows_s[columns]), "batched and one-at-a-time rows differ"
        batched.append(timing_b)
        single.append(timing_s)
        half = args.episodes // 2
        with ProcessPoolExecutor(max_workers=2) as pool:
            inner = list(pool.map(_half, [(args.checkpoint, args.seed, 100_000, half),
                                          (args.checkpoint, args.seed, 100_000 + half, args.episodes - half)]))
        split.append(max(inner))  # a persistent pool's cost: the slower half, without process start-up

    def median(rows, key):
        return float(np.median([r[key] for r in rows]))

    report = {
        "episodes": args.episodes, "env_steps": batched[0]["env_steps"], "policy_calls": batched[0]["policy_calls"],
        "batched": {k: median(batched, k) for k in ("total_s", "policy_s", "env_s", "other_s")},
        "one_at_a_time": {k: median(single, k) for k in ("total_s", "policy_s", "env_s", "other_s")},
        "two_processes_s": float(np.median(split)),
        "ms_per_episode_step_batched": 1e3 * median(batched, "total_s") / batched[0]["env_steps"],
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
