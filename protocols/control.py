"""Route control through the handle: a high-level selector drives a frozen policy by choosing z.

A schedule is one handle per *slot* of `every` policy calls from the start (after the last
slot the policy samples freely). For each target route the schedule is chosen on the fit
episodes' random streams and evaluated on held-out test episodes' streams, so the reported
number is not a property of the noise it was chosen on. Search:

- `exhaustive`: every one of the K^slots schedules, all in one batched deployment (one row per
  schedule and fit episode); the same rollouts serve every target;
- `cem`: the cross-entropy method over per-slot handle distributions, one per target:
  `population` schedules drawn from named streams per iteration, the `elites` best (fit
  success, ties by draw order) refit the distribution (smoothed), for `iterations` rounds.

A rollout succeeds for a target when it ends successfully on exactly that route. The free
baseline is the same rate for free sampling on the test episodes. For every target reached on a
test stream, the row keeps that rollout's TCP path (the first such test episode), the handle
active on each of its steps and the points where the selector decided, for the report's figure.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from slfm_cli.core import rng
from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import MAX_SEED, ConfigError
from tasks.avoiding import AvoidingEnv, route_string

from .rollout import CallLog, OpenLoopSchedule, Rollouts, StepLog, per_row

ALL_ROUTES = tuple(f"{a}{b}{c}" for a in range(2) for b in range(3) for c in range(4))
SEARCHES = ("exhaustive", "cem")
# `stream`: the scheduled calls draw their source noise from the episode's stream, as free sampling does;
# `zero`: they take the forced handle's mean (noise 0), so a fully scheduled rollout from the fixed start
# is the same on every stream and its fit score is its test score: the most the handle alone controls.
SOURCE_NOISE = ("stream", "zero")
MIN_TEST_EPISODES = 32  # held-out streams per target: fewer make its test success rate too coarse to compare
MAX_RANGE_EPISODES = 100_000  # a range's rollouts run as one batch (as deploy --episodes)
NO_PATH = {"path_episode": -1, "path": None, "path_handle": None, "path_decisions": None}  # rows with no figure path


@dataclass(frozen=True)
class ControlConfig:
    targets: tuple[str, ...]
    every: int = 5  # policy calls per slot
    slots: int = 4
    search: str = "exhaustive"
    fit_episodes: tuple[int, int] = (0, 16)  # [start, end) stream episode ids
    test_episodes: tuple[int, int] = (1000, 1032)
    population: int = 32
    elites: int = 6
    iterations: int = 4
    smoothing: float = 0.7  # new = smoothing * elite frequencies + (1 - smoothing) * old
    seed: int = 0
    source_noise: str = "stream"  # one of SOURCE_NOISE

    def to_dict(self) -> dict:
        return asdict(self)


def parse_targets(text: str) -> tuple[str, ...]:
    if text.strip() == "all":
        return ALL_ROUTES
    targets = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in targets if t not in ALL_ROUTES]
    if bad or not targets:
        raise ConfigError(f"--targets: unknown route(s) {', '.join(bad) or '(none given)'}: a route is 3 digits "
                          "(L1 0-1, L2 0-2, L3 0-3), e.g. 012, or 'all'")
    return tuple(dict.fromkeys(targets))


def parse_range(text: str, option: str, at_least: int = 1) -> tuple[int, int]:
    """'A-B' -> [A, B] inclusive as the half-open (A, B + 1), holding at_least to MAX_RANGE_EPISODES ids."""
    try:
        a, b = (int(x) for x in text.split("-"))
    except ValueError:
        raise ConfigError(f"{option} must be a range A-B of episode ids, got '{text}'") from None
    if not 0 <= a <= b < MAX_SEED:
        raise ConfigError(f"{option} must be a range A-B with 0 <= A <= B < 2**63-1, got '{text}'")
    if not at_least <= b + 1 - a <= MAX_RANGE_EPISODES:
        raise ConfigError(f"{option} must hold {at_least} to {MAX_RANGE_EPISODES} episodes, got '{text}' "
                          f"({b + 1 - a})")
    return a, b + 1


def rollout_schedules(ck: Checkpoint, physics, seed: int, schedules: np.ndarray, episodes: np.ndarray,
                      every: int, zero_noise: bool = False) -> pd.DataFrame:
    """Every schedule (S, slots) on every stream episode, one batch: rows (schedule, episode, route, success)."""
    n_s, n_e = len(schedules), len(episodes)
    rows_schedule = np.repeat(np.arange(n_s), n_e)
    rows_episode = np.tile(episodes, n_s)
    per_call = np.repeat(schedules, every, axis=1)  # (S, slots * every)
    handles = per_call[rows_schedule].T  # (calls, rows)
    runner = Rollouts(ck, seed, AvoidingEnv(len(rows_episode), physics))
    plan = None if (schedules < 0).all() else OpenLoopSchedule(handles, zero_noise)  # all free: plain deployment
    state = runner.run(runner.initial(rows_episode), schedule=plan)
    return pd.DataFrame({"schedule": rows_schedule, "episode": rows_episode,
                         "route": [route_string(d) for d in state.env.route_digits],
                         "success": state.env.success.copy()})


def schedule_paths(ck: Checkpoint, physics, seed: int, schedules: np.ndarray, episodes: np.ndarray,
                   every: int, zero_noise: bool = False) -> list[dict]:
    """Rollout i of schedule i on stream episode i, logged: its TCP path (start, then after each
    step), the handle that produced each step's action and the path indices of the slot decisions.

    Rollouts are batch-invariant, so these rows equal the same rows inside `rollout_schedules`."""
    runner = Rollouts(ck, seed, AvoidingEnv(len(episodes), physics))
    per_call = np.repeat(schedules, every, axis=1).T  # (calls, rows)
    state = runner.initial(np.asarray(episodes))
    start = state.history[:, -1, AvoidingEnv.POSITION].copy()
    steps, calls = StepLog(), CallLog()
    runner.run(state, schedule=OpenLoopSchedule(per_call, zero_noise), steps_log=steps, calls_log=calls)
    traj = per_row(steps, len(episodes))
    row, step, call = (np.concatenate(x) for x in (calls.row, calls.step, calls.call))
    handle = np.concatenate(calls.handle)
    out = []
    for i in range(len(episodes)):
        mine = row == i
        path = np.vstack([start[i], traj[i][:, AvoidingEnv.POSITION]])
        # step j (path segment j -> j + 1) executes the chunk of the last call made at or before it
        made = np.searchsorted(step[mine], np.arange(len(path) - 1), side="right") - 1
        decided = (call[mine] % every == 0) & (call[mine] < schedules.shape[1] * every)
        out.append({"path": path.astype(np.float32).reshape(-1).tolist(),
                    "path_handle": handle[mine][made].tolist(),
                    "path_decisions": step[mine][decided].tolist()})
    return out


def _reached(outcomes: pd.DataFrame, target: str) -> pd.Series:
    return (outcomes.route == target) & outcomes.success


def control(ck: Checkpoint, cfg: ControlConfig, physics) -> pd.DataFrame:
    """One row per target: chosen schedule, fit and test success, free baseline, test route histogram."""
    if not ck.policy.has_handles:
        raise ConfigError(f"method '{ck.cfg.method}' has no handles to select: only its free-sampling row exists")
    if cfg.source_noise not in SOURCE_NOISE:
        raise ConfigError(f"--source-noise must be one of {', '.join(SOURCE_NOISE)}, got '{cfg.source_noise}'")
    K = ck.policy.n_handles
    zero = cfg.source_noise == "zero"
    fit = np.arange(*cfg.fit_episodes)
    test = np.arange(*cfg.test_episodes)
    if cfg.search == "exhaustive":
        if K ** cfg.slots > 4096:
            raise ConfigError(f"--search exhaustive: {K}^{cfg.slots} schedules is too many; use --search cem")
        candidates = np.array(list(itertools.product(range(K), repeat=cfg.slots)), dtype=np.int64)
        outcomes = rollout_schedules(ck, physics, cfg.seed, candidates, fit, cfg.every, zero)
        chosen = {}
        for target in cfg.targets:
            rate = _reached(outcomes, target).groupby(outcomes.schedule).mean()
            best = int(rate.idxmax())  # the first schedule with the highest fit success
            chosen[target] = (candidates[best], float(rate.max()))
    else:
        chosen = _cem(ck, cfg, physics, fit, K)
    schedules = np.stack([chosen[t][0] for t in cfg.targets])
    tested = rollout_schedules(ck, physics, cfg.seed, schedules, test, cfg.every, zero)
    free = _free_success(ck, cfg, physics)
    hits = tested[_reached_any(tested, cfg.targets)].groupby("schedule").episode.first()
    shown = dict(zip(hits.index, schedule_paths(ck, physics, cfg.seed, schedules[hits.index.to_numpy()],
                                                 hits.to_numpy(), cfg.every, zero), strict=True)
             ) if len(hits) else {}
    rows = []
    for i, target in enumerate(cfg.targets):
        mine = tested[tested.schedule == i]
        rows.append({"target": target, "schedule": "".join(map(str, chosen[target][0])),
                     "fit_success": chosen[target][1], "test_success": float(_reached(mine, target).mean()),
                     "free_success": free[target],
                     "test_routes": mine.route.value_counts().to_json(), "fit_episodes": len(fit),
                     "test_episodes": len(test), "search": cfg.search, "every": cfg.every, "slots": cfg.slots,
                     "source_noise": cfg.source_noise,
                     **({"path_episode": int(hits[i]), **shown[i]} if i in shown else NO_PATH)})
    return pd.DataFrame(rows)


def _reached_any(tested: pd.DataFrame, targets: tuple[str, ...]) -> pd.Series:
    """Rows of the test rollouts (schedule i is target i's) that reached their own target."""
    wanted = np.asarray(targets, dtype=object)[tested.schedule.to_numpy()]
    return pd.Series((tested.route.to_numpy() == wanted) & tested.success.to_numpy(), index=tested.index)


def _free_success(ck: Checkpoint, cfg: ControlConfig, physics) -> dict[str, float]:
    """Each target's rate of ending successfully on it under free sampling, on the test streams."""
    free = rollout_schedules(ck, physics, cfg.seed, np.full((1, cfg.slots), -1), np.arange(*cfg.test_episodes),
                             cfg.every)
    return {t: float(_reached(free, t).mean()) for t in cfg.targets}


def free_baseline(ck: Checkpoint, cfg: ControlConfig, physics) -> pd.DataFrame:
    """Methods without handles: only the free-sampling rate of each target."""
    free = _free_success(ck, cfg, physics)
    n_test = cfg.test_episodes[1] - cfg.test_episodes[0]
    return pd.DataFrame([{"target": t, "schedule": "", "fit_success": np.nan, "test_success": np.nan,
                          "free_success": free[t], "test_routes": "", "fit_episodes": 0, "test_episodes": n_test,
                          "search": "none", "every": cfg.every, "slots": cfg.slots, "source_noise": "stream",
                          **NO_PATH} for t in cfg.targets])


def _cem(ck: Checkpoint, cfg: ControlConfig, physics, fit: np.ndarray, K: int) -> dict:
    probs = {t: np.full((cfg.slots, K), 1.0 / K) for t in cfg.targets}
    best = {t: (np.zeros(cfg.slots, dtype=np.int64), -1.0) for t in cfg.targets}
    for it in range(cfg.iterations):
        drawn = []
        for ti, target in enumerate(cfg.targets):
            u = rng.uniform(cfg.seed, np.arange(cfg.population), it, f"control/cem/{ti}", cfg.slots)
            cdf = np.cumsum(probs[target], axis=1)
            drawn.append(np.minimum((u[:, :, None] > cdf[None]).sum(-1), K - 1))
        population = np.concatenate(drawn)
        outcomes = rollout_schedules(ck, physics, cfg.seed, population, fit, cfg.every, cfg.source_noise == "zero")
        for ti, target in enumerate(cfg.targets):
            ids = np.arange(ti * cfg.population, (ti + 1) * cfg.population)
            rate = _reached(outcomes, target).groupby(outcomes.schedule).mean().reindex(ids).to_numpy()
            order = np.argsort(-rate, kind="stable")
            elites = population[ids[order[: cfg.elites]]]
            if rate[order[0]] > best[target][1]:
                best[target] = (population[ids[order[0]]].copy(), float(rate[order[0]]))
            freq = np.stack([np.bincount(elites[:, s], minlength=K) / cfg.elites for s in range(cfg.slots)])
            probs[target] = cfg.smoothing * freq + (1 - cfg.smoothing) * probs[target]
    return best
