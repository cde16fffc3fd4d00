"""Time the batched Avoiding physics alone: 480 envs x 250 control steps x 35 substeps.

Compares AvoidingPhysics (mujoco.rollout thread pool, 1 and 2 threads) with a Python
thread pool calling mj_step per env; prints microseconds per physics step.
Run: python -m benchmarks.bench_physics [--envs 480] [--steps 250]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

from tasks.avoiding_pointmass import CONTROL_SUBSTEPS, START, PointMassPhysics


def commands(n_envs: int, n_steps: int) -> np.ndarray:
    """Commanded positions (n_steps, n_envs, 2): a slow forward sweep with per-env lanes."""
    lanes = np.random.default_rng([0, 0]).uniform(0.28, 0.75, n_envs)
    t = np.arange(1, n_steps + 1)[:, None] / n_steps
    x = START[0] + (lanes[None] - START[0]) * np.minimum(1.0, 4.0 * t)
    y = START[1] + 0.7 * t * np.ones((1, n_envs))
    return np.stack([x, y], axis=-1)


def time_rollout(nthread: int, cmd: np.ndarray) -> float:
    physics = PointMassPhysics(nthread=nthread)
    states = physics.initial_states(cmd.shape[1])
    start = time.perf_counter()
    for c in cmd:
        states, _ = physics.step(states, c)
    elapsed = time.perf_counter() - start
    physics.close()
    return elapsed


def time_python_threads(nthread: int, cmd: np.ndarray) -> float:
    model = PointMassPhysics(nthread=1).model
    n_envs = cmd.shape[1]
    shards = np.array_split(np.arange(n_envs), nthread)
    datas = [[mujoco.MjData(model) for _ in shard] for shard in shards]
    for shard_datas in datas:
        for d in shard_datas:
            d.qpos[:] = START

    def advance(shard_index: int, c: np.ndarray) -> None:
        for env, d in zip(shards[shard_index], datas[shard_index], strict=True):
            d.ctrl[:] = c[env]
            for _ in range(CONTROL_SUBSTEPS):
                mujoco.mj_step(model, d)

    with ThreadPoolExecutor(nthread) as pool:
        start = time.perf_counter()
        for c in cmd:
            list(pool.map(advance, range(nthread), [c] * nthread))
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=480)
    parser.add_argument("--steps", type=int, default=250)
    args = parser.parse_args()
    cmd = commands(args.envs, args.steps)
    n_physics_steps = args.envs * args.steps * CONTROL_SUBSTEPS
    print(f"{args.envs} envs x {args.steps} control steps x {CONTROL_SUBSTEPS} substeps")
    for label, fn, nthread in [
        ("mujoco.rollout, 1 thread", time_rollout, 1),
        ("mujoco.rollout, 2 threads", time_rollout, 2),
        ("python threads + mj_step, 1 thread", time_python_threads, 1),
        ("python threads + mj_step, 2 threads", time_python_threads, 2),
    ]:
        elapsed = fn(nthread, cmd)
        print(f"{label:38s} {elapsed:7.2f} s  {elapsed / n_physics_steps * 1e6:6.3f} us/physics step")


if __name__ == "__main__":
    main()
