"""Batched closed-loop rollouts of a flow policy on a batch environment (Avoiding, PushT).

All live episodes advance together: one batched policy call whenever their open-loop
chunk is used up (with a fixed chunk schedule that is every `execute_steps` control
steps for all of them at once). The draws of policy call c of episode e are keyed by
(seed, e, c, purpose), so a batch of 480 and a single replayed episode draw the same
numbers, and branches that share a prefix stay matched after an intervention.

An environment supplies initial_state(episodes), snapshot/restore of a state with take and
concatenate, observation, live, steps, step(actions, active) and POSITION, the slice of an
observation frame that holds the position the call log records.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields
from typing import Protocol

import numpy as np
import torch

from slfm_cli.core import rng
from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.method_contract import sample_rows

NOISE = "policy/source_noise"
HANDLE = "policy/handle"
# A policy call's action chunk is "far" when an entry lies more than FAR_STD training standard deviations from
# the training mean (the checkpoint's action normaliser): the policy acts where no demonstration did
# (docs/guarantees.md).
FAR_STD = 10.0


@dataclass
class Intervention:
    """Per-row overrides for policy calls first_call <= c < first_call + window.

    handle >= 0 forces z; noise_branch > 0 draws the source noise inside the window from
    a branch-specific stream (FM's noise-resampling intervention). Outside the window
    every row draws from the shared streams. With `zero_noise` the forced calls inside the window
    take the handle's mean (source noise 0), as an OpenLoopSchedule's `zero_noise` does. `noise`
    sets the initial source noise of a row's calls inside the window (a noise selector's choice;
    NaN rows draw theirs), and with `fixed_handle_draw` those calls draw their handle at the
    uniform 0.5 instead of the stream's, as an OpenLoopSchedule's `fixed_handle_draw` does. With
    `fixed_after` the calls after the window draw nothing from the streams either (`fix_draws`).
    """

    first_call: np.ndarray  # (n,) int
    window: int
    handle: np.ndarray  # (n,) int, -1 = free
    noise_branch: np.ndarray  # (n,) int, 0 = shared stream
    zero_noise: bool = False
    noise: np.ndarray | None = None  # (n, initial_noise_dim) float, NaN rows: drawn from the stream
    fixed_handle_draw: bool = False
    fixed_after: bool = False


class HandleSchedule(Protocol):
    """A planner's choice of handles, asked at every policy call for the whole batch at once.

    observations: (n, obs_history, obs_dim) raw observation histories of all n batch rows;
    call_index: (n,) each row's policy-call counter; live: (n,) bool, the rows that make a
    policy call now. Returns (n,) int handles (read at the live rows), -1 = sample freely.
    A schedule whose `zero_noise` is true takes the forced handle's mean at the calls it forces
    (source noise 0), so those calls draw nothing from the streams. A schedule may also set the
    initial source noise (`source_noise(call_index)`: (n, initial_noise_dim), NaN rows drawn from
    the stream); with `fixed_handle_draw` the calls whose noise it sets draw their handle at the
    uniform 0.5 (the median of pi(.|s)), so they too draw nothing from the streams. A schedule may
    name calls that draw nothing at all (`fixed_calls(call_index)`: (n,) bool; see `fix_draws`).
    """

    def __call__(self, observations: np.ndarray, call_index: np.ndarray, live: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class OpenLoopSchedule:
    """The simple case: handles[c, r] is the handle at policy call c of batch row r (-1 = free) and
    noise[c, r] the initial source noise of that call (NaN = drawn); calls past the arrays' end sample
    freely."""

    handles: np.ndarray  # (calls, rows) int
    zero_noise: bool = False  # forced calls take the handle's mean (source noise 0)
    noise: np.ndarray | None = None  # (calls, rows, initial_noise_dim) float
    fixed_handle_draw: bool = False  # calls whose noise is set draw their handle at the uniform 0.5
    fixed_tail: bool = False  # the calls past the arrays' end draw nothing from the streams (`fix_draws`)

    def __call__(self, observations, call_index, live):
        inside = call_index < self.handles.shape[0]
        out = np.full(len(call_index), -1, dtype=np.int64)
        rows = np.flatnonzero(inside)
        out[rows] = self.handles[call_index[rows], rows]
        return out

    def source_noise(self, call_index: np.ndarray) -> np.ndarray | None:
        """(n, initial_noise_dim) the noise set at each row's call (NaN rows: drawn), or None."""
        if self.noise is None:
            return None
        out = np.full((len(call_index), self.noise.shape[2]), np.nan)
        rows = np.flatnonzero(call_index < self.noise.shape[0])
        out[rows] = self.noise[call_index[rows], rows]
        return out

    def fixed_calls(self, call_index: np.ndarray) -> np.ndarray:
        """(n,) the rows whose call lies past the schedule and draws nothing from the streams."""
        return (call_index >= self.handles.shape[0]) & self.fixed_tail


@dataclass
class RolloutState:
    env: object  # the environment's state (AvoidingState, PushTState)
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
        return RolloutState(env=type(states[0].env).concatenate([s.env for s in states]), **out)


@dataclass
class StepLog:
    """(row, episode, step, observation) of every live row after every control step."""

    rows: list[tuple[np.ndarray, ...]] = field(default_factory=list)


def per_row(log: StepLog, n_rows: int) -> list[np.ndarray]:
    """Per batch row, its observation after every logged step, in order."""
    if not log.rows:
        return [np.zeros((0, 0))] * n_rows
    row_ids = np.concatenate([r[0] for r in log.rows])
    obs = np.concatenate([r[3] for r in log.rows])
    order = np.argsort(row_ids, kind="stable")
    bounds = np.searchsorted(row_ids[order], np.arange(n_rows + 1))
    return [obs[order[bounds[i]:bounds[i + 1]]] for i in range(n_rows)]


@dataclass
class CallLog:
    """One entry per policy call and row: (episode, call, step, handle, handle entropy, position);
    `row` (the batch row) and `action` (the raw action chunk, flattened) ride along for the
    protocol's action-gap measure and stay out of `frame()`."""

    row: list[np.ndarray] = field(default_factory=list)
    action: list[np.ndarray] = field(default_factory=list)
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


def far_calls(ck: Checkpoint, log: CallLog, n_episodes: int) -> np.ndarray:
    """(n_episodes,) the policy calls of each episode (ids 0..n_episodes-1) whose action chunk is far."""
    if not log.action:
        return np.zeros(n_episodes, dtype=np.int64)
    z = ck.act_norm.encode(np.concatenate(log.action))
    far = (np.abs(z) > FAR_STD).any(axis=1)
    return np.bincount(np.concatenate(log.episode)[far], minlength=n_episodes).astype(np.int64)


class Rollouts:
    """Drives a batch environment with a checkpointed policy; keeps timing of policy vs env."""

    def __init__(self, ck: Checkpoint, seed: int, env):
        self.ck, self.seed, self.env = ck, seed, env
        d = ck.cfg.data
        self.obs_history, self.action_chunk, self.execute_steps = d.obs_history, d.action_chunk, d.execute_steps
        self.act_dim = ck.policy.act_dim // d.action_chunk
        self.policy_s = 0.0
        self.env_s = 0.0

    def initial(self, episodes: np.ndarray) -> RolloutState:
        n = len(episodes)
        self.env.restore(self.env.initial_state(episodes))
        obs = self.env.observation()
        return RolloutState(env=self.env.snapshot(),
                            history=np.repeat(obs[:, None, :], self.obs_history, axis=1),
                            chunk=np.zeros((n, self.action_chunk, self.act_dim)),
                            chunk_pos=np.full(n, self.execute_steps, dtype=np.int64),
                            calls=np.zeros(n, dtype=np.int64), episode=np.asarray(episodes, dtype=np.int64))

    def policy_call(self, state: RolloutState, rows: np.ndarray, intervention: Intervention | None,
                    calls_log: CallLog | None, schedule: HandleSchedule | None = None) -> None:
        t0 = time.perf_counter()
        policy, ck = self.ck.policy, self.ck
        ep, call = state.episode[rows], state.calls[rows]
        eps = rng.normal(self.seed, ep, call, NOISE, policy.noise_dim)
        u = rng.uniform(self.seed, ep, call, HANDLE, 1)[:, 0]
        forced = None
        if intervention is not None:
            first = intervention.first_call[rows]
            inside = (call >= first) & (call < first + intervention.window)
            branch = intervention.noise_branch[rows]
            for b in np.unique(branch[inside & (branch > 0)]):
                sel = inside & (branch == b)
                eps[sel] = rng.normal(self.seed, ep[sel], call[sel], f"{NOISE}/branch{b}", policy.noise_dim)
            forced_rows = np.where(inside, intervention.handle[rows], -1).astype(np.int64)
            if intervention.zero_noise:
                eps[forced_rows >= 0] = 0.0
            if intervention.noise is not None:
                noise = np.where(inside[:, None], intervention.noise[rows], np.nan)
                self._set_noise(eps, u, noise, intervention.fixed_handle_draw)
            if intervention.fixed_after:
                self.fix_draws(eps, u, call >= first + intervention.window)
            forced = torch.from_numpy(forced_rows)
        if schedule is not None:
            live = np.zeros(len(state.calls), dtype=bool)
            live[rows] = True
            chosen = np.asarray(schedule(state.history.copy(), state.calls.copy(), live), dtype=np.int64)
            if chosen.shape != live.shape:
                raise ValueError(f"a handle schedule must return one handle per batch row ({len(live)})")
            chosen = chosen[rows]
            if (chosen >= policy.n_handles).any() or (chosen < -1).any():
                raise ValueError(f"a handle schedule must return handles in [-1, {policy.n_handles})")
            if not policy.has_handles and (chosen >= 0).any():
                raise ValueError("this policy has no handles to schedule")
            if getattr(schedule, "zero_noise", False):
                eps[chosen >= 0] = 0.0
            set_noise = getattr(schedule, "source_noise", None)
            noise = set_noise(state.calls.copy()) if set_noise is not None else None
            if noise is not None:
                self._set_noise(eps, u, noise[rows], getattr(schedule, "fixed_handle_draw", False))
            fixed_calls = getattr(schedule, "fixed_calls", None)
            if fixed_calls is not None:
                self.fix_draws(eps, u, np.asarray(fixed_calls(state.calls.copy()), dtype=bool)[rows])
            chosen = torch.from_numpy(chosen)
            forced = chosen if forced is None else torch.where(forced >= 0, forced, chosen)
        obs = ck.obs_norm.encode(state.history[rows].reshape(len(rows), -1))
        out = sample_rows(policy, torch.from_numpy(obs).float(), torch.from_numpy(u).float(),
                          torch.from_numpy(eps).float(), handle=forced)
        action = ck.act_norm.decode(out.action.double().numpy())
        state.chunk[rows] = action.reshape(len(rows), self.action_chunk, self.act_dim)
        state.chunk_pos[rows] = 0
        if calls_log is not None:
            p = out.probs.double().numpy()
            calls_log.row.append(rows.copy())
            calls_log.action.append(action.copy())
            calls_log.episode.append(ep.copy())
            calls_log.call.append(call.copy())
            calls_log.step.append(self.env.steps()[rows])
            calls_log.handle.append(out.handle.numpy().astype(np.int64))
            calls_log.entropy.append(-(p * np.log(np.clip(p, 1e-300, None))).sum(-1))
            calls_log.position.append(state.history[rows, -1, self.env.POSITION].copy())
        state.calls[rows] += 1
        self.policy_s += time.perf_counter() - t0

    def _set_noise(self, eps: np.ndarray, u: np.ndarray, noise: np.ndarray, fixed_handle_draw: bool) -> None:
        """Put a selector's initial source noise (rows of `noise` that are not NaN) into the calls' draws; with
        fixed_handle_draw those calls draw their handle at the uniform 0.5."""
        d = self.ck.policy.initial_noise_dim
        if noise.shape[1] != d:
            raise ValueError(f"a noise schedule must set {d} numbers per call (the policy's initial_noise_dim), "
                             f"got {noise.shape[1]}")
        given = ~np.isnan(noise).any(axis=1)
        eps[given, :d] = noise[given]
        if fixed_handle_draw:
            u[given] = 0.5

    def fix_draws(self, eps: np.ndarray, u: np.ndarray, rows: np.ndarray) -> None:
        """The calls at `rows` (a mask) draw nothing from the streams: their handle at the uniform 0.5 (the
        median of pi(.|s)) and their initial source noise 0 (a sampler's per-step noise stays on the streams)."""
        eps[rows, :self.ck.policy.initial_noise_dim] = 0.0
        u[rows] = 0.5

    def run(self, state: RolloutState, intervention: Intervention | None = None,
            calls_log: CallLog | None = None, steps_log: StepLog | None = None,
            stop_at_call: np.ndarray | None = None, on_step=None,
            schedule: HandleSchedule | None = None) -> RolloutState:
        """Advance every live row until it is done (or, per row, about to make call `stop_at_call`).

        `schedule` (a planner) chooses the handle at every policy call of every row; an
        intervention's forced handle, where one is active, takes precedence.
        """
        self.env.restore(state.env)
        while True:
            live = self.env.live()
            if stop_at_call is not None:
                live &= ~((state.chunk_pos >= self.execute_steps) & (state.calls >= stop_at_call))
            if not live.any():
                break
            need = np.flatnonzero(live & (state.chunk_pos >= self.execute_steps))
            if len(need):
                self.policy_call(state, need, intervention, calls_log, schedule)
            t0 = time.perf_counter()
            rows = np.flatnonzero(live)
            actions = np.zeros((len(live), self.act_dim))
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
