"""Free deployment in Avoiding: rollout -> evaluate -> one row per episode."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint
from tasks.avoiding import AvoidingEnv, route_string

from .rollout import CallLog, Rollouts, StepLog


def deploy_avoiding(ck: Checkpoint, seed: int, n_episodes: int, physics, progress: bool = True,
                    keep_trajectories: bool = True):
    """Run n_episodes free rollouts together on a backend's physics; returns (episodes, steps, timing)."""
    t_start = time.perf_counter()
    env = AvoidingEnv(n_episodes, physics)
    runner = Rollouts(ck, seed, env)
    state = runner.initial(np.arange(n_episodes))
    calls, steps = CallLog(), (StepLog() if keep_trajectories else None)
    with _bar(progress, n_episodes) as (bar, task):
        state = runner.run(state, calls_log=calls, steps_log=steps,
                           on_step=lambda live: bar.update(task, completed=n_episodes - live))
    env_state = state.env
    routes = [route_string(d) for d in env_state.route_digits]
    call_df = calls.frame()
    handles = call_df.sort_values(["episode", "call"]).groupby("episode").handle.apply(list)
    episodes = pd.DataFrame({
        "method": ck.cfg.method, "seed": ck.cfg.seed, "eval_seed": seed, "backend": physics.name,
        "l3_radius": physics.l3_radius, "episode": np.arange(n_episodes), "success": env_state.success,
        "collision": env_state.collision,
        "steps": env_state.steps, "route": routes, "n_calls": state.calls,
        "handles": [np.asarray(handles.get(e, []), dtype=np.int16) for e in range(n_episodes)],
    })
    steps_df = _steps_frame(steps, ck, seed) if steps is not None else None
    total = time.perf_counter() - t_start
    timing = {"total_s": total, "policy_s": runner.policy_s, "env_s": runner.env_s,
              "other_s": total - runner.policy_s - runner.env_s,
              "control_steps": int(env_state.steps.sum()), "policy_calls": int(state.calls.sum())}
    return episodes, steps_df, timing


def _steps_frame(log: StepLog, ck: Checkpoint, seed: int) -> pd.DataFrame:
    ep = np.concatenate([r[1] for r in log.rows])
    step = np.concatenate([r[2] for r in log.rows])
    obs = np.concatenate([r[3] for r in log.rows])
    df = pd.DataFrame({"method": ck.cfg.method, "seed": ck.cfg.seed, "eval_seed": seed, "episode": ep,
                       "step": step.astype(np.int16), "des_x": obs[:, 0], "des_y": obs[:, 1],
                       "x": obs[:, 2], "y": obs[:, 3]})
    return df.sort_values(["episode", "step"], kind="stable").reset_index(drop=True)


class _bar:
    def __init__(self, enabled: bool, total: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("episodes done"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), disable=not enabled)
        self.total = total

    def __enter__(self):
        self.progress.__enter__()
        return self.progress, self.progress.add_task("deploy", total=self.total)

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)


