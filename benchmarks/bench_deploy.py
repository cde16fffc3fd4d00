"""Avoiding deployment cost: batched vs one episode at a time, and physics alone.

1. Batched free deployment of --episodes rollouts (the `slfm deploy` code path) on the
   checkpoint's backend (or --backend), with its split into policy, environment and the rest;
   on d3il the environment is further split into the IK and the MuJoCo physics steps.
2. Physics alone: the very same env steps (the commanded positions the deployment produced,
   row for row and step for step) replayed through AvoidingEnv with no policy, on both cores.
3. The same episodes deployed one at a time (--single N of them, scaled to all).

Run: python -m benchmarks.bench_deploy --checkpoint RUN_DIR [--episodes 480] [--single 48] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from protocols.deploy import deploy
from slfm_cli.core import checkpoint
from tasks.avoiding import AvoidingEnv, evaluation_backend, make_physics
from tasks.avoiding_task import AvoidingTask


def physics_alone(steps, backend: str, radius: float) -> tuple[float, int]:
    """Replay the deployment's commanded positions: identical MuJoCo work, no policy."""
    n = int(steps.episode.max()) + 1
    horizon = int(steps.step.max())
    commanded = np.zeros((horizon + 1, n, 2))
    live = np.zeros((horizon + 1, n), dtype=bool)
    ep, st = steps.episode.to_numpy(), steps.step.to_numpy()
    commanded[st, ep, 0], commanded[st, ep, 1] = steps.des_x.to_numpy(), steps.des_y.to_numpy()
    live[st, ep] = True
    physics = make_physics(backend, radius, nthread=2)
    env = AvoidingEnv(n, physics)
    start = time.perf_counter()
    for t in range(1, horizon + 1):
        env.step_to(np.where(live[t][:, None], commanded[t], env.commanded()), active=live[t])
    elapsed = time.perf_counter() - start
    physics.close()
    return elapsed, int(live.sum())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--episodes", type=int, default=480)
    parser.add_argument("--single", type=int, default=48, help="episodes run one at a time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", default=None, help="default: the checkpoint's")
    parser.add_argument("--repeats", type=int, default=5,
                        help="deployment / physics-alone pairs, run alternately; medians are reported")
    args = parser.parse_args()
    ck = checkpoint.load(args.checkpoint, expect_task="avoiding")
    backend, radius = evaluation_backend(ck.cfg.env.backend, ck.cfg.env.l3_radius, args.backend,
                                         allow_backend_change=True)
    timings, physics_times = [], []
    for _ in range(args.repeats):
        physics = make_physics(backend, radius, nthread=2)
        task = AvoidingTask()
        episodes, steps, timing = deploy(ck, task, task.on_physics(physics), args.seed, args.episodes, progress=False)
        timing.update(ik_s=getattr(physics, "ik_s", 0.0), mujoco_s=getattr(physics, "mujoco_s", 0.0))
        physics.close()
        physics_s, physics_steps = physics_alone(steps, backend, radius)
        timings.append(timing)
        physics_times.append(physics_s)
    single_s, single_steps = 0.0, 0
    for e in range(args.single):
        t0 = time.perf_counter()
        single_steps += _single_episode(ck, args.seed, e, backend, radius)
        single_s += time.perf_counter() - t0

    ratios = [t["total_s"] / p for t, p in zip(timings, physics_times, strict=True)]

    def median(key: str) -> float:
        return float(np.median([t[key] for t in timings]))

    result = {
        "backend": backend, "episodes": args.episodes, "repeats": args.repeats,
        "control_steps": timing["env_steps"], "success": float(episodes.success.mean()),
        "batched_ik_s": median("ik_s"), "batched_mujoco_s": median("mujoco_s"),
        "batched_ms_per_episode_step": median("total_s") / timing["env_steps"] * 1e3,
        "policy_calls": timing["policy_calls"], "batched_total_s": median("total_s"),
        "batched_policy_s": median("policy_s"), "batched_env_s": median("env_s"),
        "batched_other_s": median("other_s"), "physics_alone_s": float(np.median(physics_times)),
        "physics_steps_replayed": physics_steps,
        "ratio_batched_to_physics": float(np.median(ratios)),
        "ratio_each_repeat": [round(r, 3) for r in ratios],
        "single_s_per_episode": single_s / max(args.single, 1),
        "single_scaled_to_all_s": single_s / max(args.single, 1) * args.episodes,
        "single_ms_per_control_step": single_s / max(single_steps, 1) * 1e3,
    }
    print(json.dumps(result, indent=2))


def _single_episode(ck, seed: int, episode: int, backend: str, radius: float) -> int:
    """One episode alone on one thread; returns its control steps."""
    from protocols.rollout import Rollouts

    physics = make_physics(backend, radius, nthread=1)
    try:
        runner = Rollouts(ck, seed, AvoidingEnv(1, physics))
        return int(runner.run(runner.initial(np.array([episode]))).env.steps.sum())
    finally:
        physics.close()


if __name__ == "__main__":
    main()
