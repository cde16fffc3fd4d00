"""Batched closed-loop rollouts of a flow policy in Avoiding.

All live episodes advance together: one batched policy call whenever their open-loop
chunk is used up (with a fixed chunk schedule that is every `execute_steps` control
steps for all of them at once). The draws of policy call c of episode e are keyed by
(seed, e, c, purpose), so a batch of 480 and a single replayed episode draw the same
numbers, and branches that share a prefix stay matched after an intervention.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import numpy as np
import torch

from slfm_cli import rng
from slfm_cli.checkpoint import Checkpoint
from slfm_cli.policy import sample_rows
from tasks.avoiding import AvoidingEnv, AvoidingState

NOISE = "policy/source_noise"
HANDLE = "policy/handle"


@dataclass
class Intervention:
    """Per-row overrides for policy calls first_call <= c < first_call + window.

    handle >= 0 forces z; noise_branch > 0 draws the source noise inside the window from
    a branch-specific stream (FM's noise-resampling intervention). Outside the window
    every row draws from the shared streams.
    """

    first_call: np.ndarray  # (n,) int
    window: int
    handle: np.ndarray  # (n,) int, -1 = free
    noise_branch: np.ndarray  # (n,) int, 0 = shared stream


@dataclass
class RolloutState:
    env: AvoidingState
    history: np.ndarray  # (n, obs_history, obs_dim) raw observations, oldest first
    chunk: np.ndarray  # (n, action_chunk, act_dim) raw actions of the last policy call
    chunk_pos: np.ndarray  # (n,) next chunk index to execute
    calls: np.ndarray  # (n,) policy calls made so far
    episode: np.ndarray  # (n,) stream episode id

    def take(self, idx) -> RolloutState:
        idx = np.asarray(idx)
        out = {f.name: getattr(self, f.name)[idx].copy() for f in fields(self) if f.name != "env"}
        return RolloutState(env=self.env.take(idx), **out)

    @staticmethod
    def concatenate(states: list[RolloutState]) -> RolloutState:
        out = {f.name: np.concatenate([getattr(s, f.name) for s in states]) for f in fields(RolloutState)
               if f.name != "env"}
        return RolloutState(env=AvoidingState.concatenate([s.env for s in states]), **out)


@dataclass
class StepLog:
    """(row, episode, step, observation) of every live row after every control step."""

    rows: list[tuple[np.ndarray, ...]] = field(default_factory=list)


@dataclass
class CallLog:
    """One entry per policy call and row: (episode, call, step, handle, handle entropy, y)."""

    episode: list[np.ndarray] = field(default_factory=list)
    call: list[np.ndarray] = field(default_factory=list)
    step: list[np.ndarray] = field(default_factory=list)
    handle: list[np.ndarray] = field(default_factory=list)
    entropy: list[np.ndarray] = field(default_factory=list)
    position: list[np.ndarray] = field(default_factory=list)

    def frame(self):
        import pandas as pd

        if not self.episode:
            return pd.DataFrame(columns=["episode", "call", "step", "handle", "entropy", "x", "y"])
        pos = np.concatenate(self.position)
        return pd.DataFrame({"episode": np.concatenate(self.episode), "call": np.concatenate(self.call),
                             "step": np.concatenate(self.step), "handle": np.concatenate(self.handle),
                             "entropy": np.concatenate(self.entropy), "x": pos[:, 0], "y": pos[:, 1]})


class Rollouts:
    """Drives an AvoidingEnv with a checkpointed policy; keeps timing of policy vs env."""

    def __init__(self, ck: Checkpoint, seed: int, env: AvoidingEnv):
        self.ck, self.seed, self.env = ck, seed, env
        d = ck.cfg.data
        self.obs_history, self.action_chunk, self.execute_steps = d.obs_history, d.action_chunk, d.execute_steps
        self.policy_s = 0.0
        self.env_s = 0.0

    def initial(self, episodes: np.ndarray) -> RolloutState:
        n = len(episodes)
        self.env.restore(AvoidingEnv(n, self.env.physics).snapshot())
        obs = self.env.observation()
        return RolloutState(env=self.env.snapshot(),
                            history=np.repeat(obs[:, None, :], self.obs_history, axis=1),
                            chunk=np.zeros((n, self.action_chunk, 2)),
                            chunk_pos=np.full(n, self.execute_steps, dtype=np.int64),
                            calls=np.zeros(n, dtype=np.int64), episode=np.asarray(episodes, dtype=np.int64))

    def policy_call(self, state: RolloutState, rows: np.ndarray, intervention: Intervention | None,
                    calls_log: CallLog | None) -> None:
        t0 = time.perf_counter()
        policy, ck = self.ck.policy, self.ck
        ep, call = state.episode[rows], state.calls[rows]
        eps = rng.normal(self.seed, ep, call, NOISE, policy.act_dim)
        u = rng.uniform(self.seed, ep, call, HANDLE, 1)[:, 0]
        forced = None
        if intervention is not None:
            first = intervention.first_call[rows]
            inside = (call >= first) & (call < first + intervention.window)
            branch = intervention.noise_branch[rows]
            for b in np.unique(branch[inside & (branch > 0)]):
                sel = inside & (branch == b)
                eps[sel] = rng.normal(self.seed, ep[sel], call[sel], f"{NOISE}/branch{b}", policy.act_dim)
            forced = torch.from_numpy(np.where(inside, intervention.handle[rows], -1).astype(np.int64))
        obs = ck.obs_norm.encode(state.history[rows].reshape(len(rows), -1))
        out = sample_rows(policy, torch.from_numpy(obs).float(), torch.from_numpy(u).float(),
                          torch.from_numpy(eps).float(), handle=forced)
        action = ck.act_norm.decode(out.action.double().numpy())
        state.chunk[rows] = action.reshape(len(rows), self.action_chunk, 2)
        state.chunk_pos[rows] = 0
        if calls_log is not None:
            p = out.probs.double().numpy()
            calls_log.episode.append(ep.copy())
            calls_log.call.append(call.copy())
            calls_log.step.append(self.env.steps()[rows])
            calls_log.handle.append(out.handle.numpy().astype(np.int64))
            calls_log.entropy.append(-(p * np.log(np.clip(p, 1e-300, None))).sum(-1))
            calls_log.position.append(state.history[rows, -1, 2:4].copy())
        state.calls[rows] += 1
        self.policy_s += time.perf_counter() - t0

    def run(self, state: RolloutState, intervention: Intervention | None = None,
            calls_log: CallLog | None = None, steps_log: StepLog | None = None,
            stop_at_call: np.ndarray | None = None, on_step=None) -> RolloutState:
        """Advance every live row until it is done (or, per row, about to make call `stop_at_call`)."""
        self.env.restore(state.env)
        while True:
            live = self.env.live()
            if stop_at_call is not None:
                live &= ~((state.chunk_pos >= self.execute_steps) & (state.calls >= stop_at_call))
            if not live.any():
                break
            need = np.flatnonzero(live & (state.chunk_pos >= self.execute_steps))
            if len(need):
                self.policy_call(state, need, intervention, calls_log)
            t0 = time.perf_counter()
            rows = np.flatnonzero(live)
            actions = np.zeros((len(live), 2))
            actions[rows] = state.chunk[rows, state.chunk_pos[rows]]
            result = self.env.step(actions, active=live)
            state.chunk_pos[rows] += 1
            state.history[rows, :-1] = state.history[rows, 1:]
            state.history[rows, -1] = result.obs[rows]
            self.env_s += time.perf_counter() - t0
            if steps_log is not None:
                steps_log.rows.append((rows, state.episode[rows], result.steps[rows], result.obs[rows]))
            if on_step is not None:
                on_step(int(self.env.live().sum()))
        state.env = self.env.snapshot()
        return state
