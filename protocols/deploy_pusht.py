"""Free deployment in PushT: rollout -> evaluate -> one row per test episode (its reset seed)."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint
from tasks.pusht import MAX_STEPS, TEST_SEED, PushTEnv, block_pose, main_side, side_name

from .rollout import CallLog, Rollouts, StepLog


def deploy_pusht(ck: Checkpoint, seed: int, n_episodes: int, first_seed: int = TEST_SEED,
                 keep_trajectories: bool = True, max_steps: int = MAX_STEPS, batch: bool = True):
    """Run test episodes 0..n-1 (reset seeds first_seed + e) together, or one at a time with
    batch=False (the same rows: streams are keyed per episode); returns (episodes, steps, timing)."""
    t_start = time.perf_counter()
    env = PushTEnv(first_seed=first_seed, max_steps=max_steps)
    runner = Rollouts(ck, seed, env)
    calls, steps = CallLog(), (StepLog() if keep_trajectories else None)
    groups = [np.arange(n_episodes)] if batch else [np.array([e]) for e in range(n_episodes)]
    finals, n_calls = [], []
    for episodes in groups:
        state = runner.run(runner.initial(episodes), calls_log=calls, steps_log=steps)
        finals.append(state.env)
        n_calls.append(state.calls)
    final = type(finals[0]).concatenate(finals)
    call_df = calls.frame()
    handles = call_df.sort_values(["episode", "call"]).groupby("episode").handle.apply(list)
    episodes_df = pd.DataFrame({
        "method": ck.cfg.method, "seed": ck.cfg.seed, "eval_seed": seed, "backend": env.name,
        "episode": np.arange(n_episodes), "reset_seed": final.reset_seed, "max_coverage": final.score,
        "final_coverage": final.coverage, "success": final.success, "steps": final.steps,
        "first_contact_side": [side_name(s) for s in final.first_contact_side],
        "first_contact_step": final.first_contact_step,
        "main_contact_side": [side_name(s) for s in main_side(final.contact_steps)],
        "n_calls": np.concatenate(n_calls),
        "handles": [np.asarray(handles.get(e, []), dtype=np.int16) for e in range(n_episodes)],
    })
    steps_df = _steps_frame(steps, ck, seed) if steps is not None else None
    total = time.perf_counter() - t_start
    timing = {"total_s": total, "policy_s": runner.policy_s, "env_s": runner.env_s,
              "other_s": total - runner.policy_s - runner.env_s, "env_steps": int(final.steps.sum()),
              "policy_calls": int(episodes_df.n_calls.sum()), "batched": batch}
    return episodes_df, steps_df, timing


def _steps_frame(log: StepLog, ck: Checkpoint, seed: int) -> pd.DataFrame:
    """Agent position and block pose after every env step."""
    ep = np.concatenate([r[1] for r in log.rows])
    step = np.concatenate([r[2] for r in log.rows])
    obs = np.concatenate([r[3] for r in log.rows])
    pose = block_pose(obs)
    df = pd.DataFrame({"method": ck.cfg.method, "seed": ck.cfg.seed, "eval_seed": seed, "episode": ep,
                       "step": step.astype(np.int16), "agent_x": obs[:, 18], "agent_y": obs[:, 19],
                       "block_x": pose[:, 0], "block_y": pose[:, 1], "block_angle": pose[:, 2]})
    return df.sort_values(["episode", "step"], kind="stable").reset_index(drop=True)
