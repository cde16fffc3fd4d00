"""Free deployment of any simulated task: rollout -> evaluate -> one row per episode (and per step).

Episodes 0..n-1 run together on the task's simulator (or one at a time with batch=False: the same rows,
since the streams are keyed per episode); the episodes table holds the run's identity, the evaluation's
identity columns, the task's per-episode columns (tasks/*: success, steps, the outcome and its own
metrics), the policy calls made, the handle of each call and `far_actions`, the calls whose actions lie far
outside the training actions (rollout.FAR_STD); the per-step table the task's columns of
every observation frame after every env step.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.tables import BOOL, INT, STR, TableSchema
from slfm_cli.core.task_contract import Evaluation, Task

from .rollout import CallLog, Rollouts, StepLog, far_calls


def episodes_schema(task: Task) -> TableSchema:
    """The per-episode table (`TASK_episodes`): the run, success, steps and outcome, and the task's own columns."""
    return TableSchema({"method": STR, "seed": INT, "episode": INT, "success": BOOL, "steps": INT,
                        task.outcome_name: STR, **task.episode_schema}, ("method", "seed", "eval_seed", "episode"))


def steps_schema(task: Task) -> TableSchema:
    """The per-step table (`TASK_steps`): the run, episode and step, and the task's columns of each frame."""
    return TableSchema({"method": STR, "seed": INT, "episode": INT, "step": INT, **task.step_schema},
                       ("method", "seed", "eval_seed", "episode", "step"))


def deploy(ck: Checkpoint, task: Task, evaluation: Evaluation, seed: int, n_episodes: int, progress: bool = True,
           keep_trajectories: bool = True, batch: bool = True):
    """Run n_episodes free rollouts; returns (episodes, steps or None, timing)."""
    t_start = time.perf_counter()
    sim = evaluation.make()
    try:
        runner = Rollouts(ck, seed, sim)
        calls, steps = CallLog(), (StepLog() if keep_trajectories else None)
        groups = [np.arange(n_episodes)] if batch else [np.array([e]) for e in range(n_episodes)]
        finals, n_calls = [], []
        with _bar(progress, n_episodes) as (bar, bar_task):
            done = 0
            for episodes in groups:
                state = runner.run(runner.initial(episodes), calls_log=calls, steps_log=steps,
                                   on_step=lambda live, before=done, n=len(episodes):
                                   bar.update(bar_task, completed=before + n - live))
                done += len(episodes)
                finals.append(state.env)
                n_calls.append(state.calls)
    finally:
        sim.close()
    final = type(finals[0]).concatenate(finals) if len(finals) > 1 else finals[0]
    ids = np.arange(n_episodes)
    call_df = calls.frame()
    handles = call_df.sort_values(["episode", "call"]).groupby("episode").handle.apply(list)
    episodes_df = pd.DataFrame({
        "method": ck.cfg.method, "seed": ck.cfg.seed, "eval_seed": seed, **evaluation.columns, "episode": ids,
        **task.episode_columns(final, ids, evaluation), "n_calls": np.concatenate(n_calls),
        "handles": [np.asarray(handles.get(e, []), dtype=np.int16) for e in range(n_episodes)],
        "far_actions": far_calls(ck, calls, n_episodes),
    })
    steps_df = _steps_frame(task, steps, ck, seed) if steps is not None else None
    total = time.perf_counter() - t_start
    timing = {"total_s": total, "policy_s": runner.policy_s, "env_s": runner.env_s,
              "other_s": total - runner.policy_s - runner.env_s, "env_steps": int(task.episode_steps(final).sum()),
              "policy_calls": int(episodes_df.n_calls.sum()), "batched": batch}
    return episodes_df, steps_df, timing


def _steps_frame(task: Task, log: StepLog, ck: Checkpoint, seed: int) -> pd.DataFrame:
    """The task's columns of every observation frame after every env step, in (episode, step) order."""
    ep = np.concatenate([r[1] for r in log.rows])
    step = np.concatenate([r[2] for r in log.rows])
    obs = np.concatenate([r[3] for r in log.rows])
    df = pd.DataFrame({"method": ck.cfg.method, "seed": ck.cfg.seed, "eval_seed": seed, "episode": ep,
                       "step": step.astype(np.int16), **task.step_columns(obs)})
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
