"""Avoiding deployment cost: batched vs one episode at a time, and physics alone.

1. Batched free deployment of --episodes rollouts (the `slfm deploy` code path), with its
   split into policy, environment and the rest.
2. Physics alone: the very same MuJoCo steps (the commanded positions the deployment
   produced, row for row and step for step) replayed through AvoidingEnv with no policy,
   using both cores.
3. The same episodes deployed one at a time (--single N of them, scaled to all).

Run: python -m benchmarks.bench_deploy --checkpoint RUN_DIR [--episodes 480] [--single 48] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from protocols.deploy import deploy_avoiding
from slfm_cli import checkpoint
from tasks.avoiding import AvoidingEnv
from tasks.avoiding_pointmass import PointMassPhysics


def physics_alone(steps) -> tuple[float, int]:
    """Replay the deployment's commanded positions: identical MuJoCo work, no policy."""
    n = int(steps.episode.max()) + 1
    horizon = int(steps.step.max())
    commanded = np.zeros((horizon + 1, n, 2))
    live = np.zeros((horizon + 1, n), dtype=bool)
    ep, st = steps.episode.to_numpy(), steps.step.to_numpy()
    commanded[st, ep, 0], commanded[st, ep, 1] = steps.des_x.to_numpy(), steps.des_y.to_numpy()
    live[st, ep] = True
    physics = PointMassPhysics(nthread=2)
    env = AvoidingEnv(n, physics)
    previous = env.commanded()
    start = time.perf_counter()
    for t in range(1, horizon + 1):
        actions = np.where(live[t][:, None], commanded[t] - previous, 0.0)
        env.step(actions, active=live[t])
        previous = np.where(live[t][:, None], commanded[t], previous)
    elapsed = time.perf_counter() - start
    physics.close()
    return elapsed, int(live.sum())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=int, default=480)
    parser.add_argument("--single", type=int, default=48, help="episodes run one at a time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=5,
                        help="deployment / physics-alone pairs, run alternately; medians are reported")
    args = parser.parse_args()
    ck = checkpoint.load(args.checkpoint, expect_task="avoiding")
    timings, physics_times = [], []
    for _ in range(args.repeats):
        episodes, steps, timing = deploy_avoiding(ck, args.seed, args.episodes, progress=False)
        physics_s, physics_steps = physics_alone(steps)
        timings.append(timing)
        physics_times.append(physics_s)
    single_s = 0.0
    for e in range(args.single):
        t0 = time.perf_counter()
        _single_episode(ck, args.seed, e)
        single_s += time.perf_counter() - t0

    ratios = [t["total_s"] / p for t, p in zip(timings, physics_times, strict=True)]

    def median(key: str) -> float:
        return float(np.median([t[key] for t in timings]))

    result = {
        "episodes": args.episodes, "repeats": args.repeats, "control_steps": timing["control_steps"],
        "policy_calls": timing["policy_calls"], "batched_total_s": median("total_s"),
        "batched_policy_s": median("policy_s"), "batched_env_s": median("env_s"),
        "batched_other_s": median("other_s"), "physics_alone_s": float(np.median(physics_times)),
        "physics_steps_replayed": physics_steps,
        "ratio_batched_to_physics": float(np.median(ratios)),
        "ratio_each_repeat": [round(r, 3) for r in ratios],
        "single_s_per_episode": single_s / max(args.single, 1),
        "single_scaled_to_all_s": single_s / max(args.single, 1) * args.episodes,
    }
    print(json.dumps(result, indent=2))


def _single_episode(ck, seed: int, episode: int) -> None:
    from protocols.rollout import Rollouts

    physics = PointMassPhysics(nthread=1)
    try:
        runner = Rollouts(ck, seed, AvoidingEnv(1, physics))
        runner.run(runner.initial(np.array([episode])))
    finally:
        physics.close()


if __name__ == "__main__":
    main()
