"""Route control (outcome control, on any simulated task): a high-level selector drives a frozen policy
through one of its latents toward a target outcome label (Avoiding: a route).

A schedule sets, for each *slot* of `every` policy calls from the start, what the selector
controls (after the last slot the policy samples freely). The *interface* says what that is:

- `handle`: the SL-FM handle z (methods with handles only);
- `noise`: the initial source noise eps, the latent every flow or diffusion policy has (DSRL's
  steering target). For a method with handles the handle is then drawn as in free sampling;
  a sampler that draws fresh noise at its steps (DDPM) keeps that per-step noise on the streams
  (`Method.initial_noise_dim` is the part the selector sets);
- `both`: the handle and the noise.

Noise comes in two action spaces. `codebook` (the equal-information comparison with the handle):
M atoms (default 4 = K) drawn once per run from the named stream `control/noise-atoms` and stored
in the table; a schedule picks one atom per slot, so with M = K it has as many schedules and
bits per slot as a handle schedule (`both`: a (handle, atom) pair per slot). `continuous`: a
noise vector per slot, bounded to +-NOISE_BOUND per coordinate (the PPO selector's Box).

For each target route the schedule is chosen on the fit episodes' random streams and evaluated
on held-out test episodes' streams, so the reported number is not a property of the noise it
was chosen on. Search:

- `exhaustive` (categorical spaces): every one of the options^slots schedules, all in one batched
  deployment (one row per schedule and fit episode); the same rollouts serve every target;
- `cem`: the cross-entropy method, one search per target, `population` schedules drawn from
  named streams per iteration and the `elites` best (fit success, ties by draw order) refitting
  the distribution (smoothed) for `iterations` rounds: per-slot categorical distributions over
  the options, or per-slot Gaussians over noise vectors (mean 0 and s.d. 1 at the start: the
  source's own distribution).

`source_noise`: `stream`, the draws a schedule does not set at its calls come from the episode's
streams as in free sampling; `zero`, they take fixed values (the handle interface: the forced
handle's mean, noise 0; the noise interface on a method with handles: the handle drawn at the
uniform 0.5, the median of pi(.|s)), and so do the calls after the last slot (the handle drawn at
the uniform 0.5, source noise 0: nothing of a rollout is left to the streams but a sampler's
per-step noise, so where every episode starts alike, as on Avoiding, fit and test success agree).
With `stream` the calls after the last slot sample freely. Column `tail_noise`: what the calls after
the last slot drew (tables made before it existed sampled them freely under either value).

A rollout succeeds for a target when it ends successfully with exactly that outcome (Avoiding: the route). The free
baseline is the same rate for free sampling on the test episodes; per target the table keeps
both outcomes per test stream (`test_hits`, `free_hits`) for the controllability gap, and the
best-of-N curve (`budget_*`): the schedule the search would choose from its first N candidates
(N = 1, 2, 4, ... up to its budget; exhaustive candidates in a keyed random order) with its fit
and test success. For every target reached on a test stream, the row keeps that rollout's
path (the first such test episode), the handle active on each of its steps and the points where
the selector decided, for the report's figure.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from slfm_cli.core import rng
from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import MAX_SEED, ConfigError
from slfm_cli.core.tables import FLOAT_NA, INT, STR, TableSchema
from slfm_cli.core.task_contract import Evaluation, Task

from .rollout import CallLog, OpenLoopSchedule, Rollouts, StepLog, per_row

SEARCHES = ("exhaustive", "cem")
INTERFACES = ("handle", "noise", "both")
NOISE_SPACES = ("codebook", "continuous")
DEFAULT_ATOMS = 4  # = the paper's K: a codebook schedule then carries a handle schedule's bits per slot
MAX_ATOMS = 64
NOISE_BOUND = 3.0  # continuous noise per coordinate: a source draw lies within +-3 with probability 0.997
# `stream` / `zero`: see the module docstring
SOURCE_NOISE = ("stream", "zero")
MIN_TEST_EPISODES = 32  # held-out streams per target: fewer make its test success rate too coarse to compare
MAX_RANGE_EPISODES = 100_000  # a range's rollouts run as one batch (as deploy --episodes)
MAX_EXHAUSTIVE = 4096  # schedules an exhaustive search rolls out on every fit stream
MAX_SEARCH_STEPS = 2**28  # env steps a search may take: its rollouts (schedules x fit streams) x the task's horizon
NO_PATH = {"path_episode": -1, "path": None, "path_handle": None, "path_decisions": None}  # rows with no figure path


# The per-target table (`TASK_control`), for every task alike.
CONTROL_SCHEMA = TableSchema(
    {"method": STR, "seed": INT, "target": STR, "search": STR, "slots": INT, "every": INT, "fit_episodes": INT,
     "fit_success": FLOAT_NA, "test_success": FLOAT_NA, "free_success": FLOAT_NA},
    ("method", "seed", "search", "slots", "every", "source_noise", "fit_episodes", "interface", "noise_space", "atoms",
     "target"))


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
    smoothing: float = 0.7  # new = smoothing * elite statistics + (1 - smoothing) * old
    seed: int = 0
    source_noise: str = "stream"  # one of SOURCE_NOISE
    interface: str = "handle"  # one of INTERFACES
    noise_space: str = ""  # interface noise / both: one of NOISE_SPACES
    atoms: int = 0  # noise_space codebook: M

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise ConfigError(f"--interface must be one of {', '.join(INTERFACES)}, got '{self.interface}'")
        if self.source_noise not in SOURCE_NOISE:
            raise ConfigError(f"--source-noise must be one of {', '.join(SOURCE_NOISE)}, got '{self.source_noise}'")
        if self.interface == "handle":
            if self.noise_space or self.atoms:
                raise ConfigError("--noise-space and --atoms describe the noise a selector sets: they need "
                                  "--interface noise or both")
        elif self.noise_space not in NOISE_SPACES:
            raise ConfigError(f"--noise-space must be one of {', '.join(NOISE_SPACES)}, got '{self.noise_space}'")
        elif (self.noise_space == "codebook") != (self.atoms > 0) or not 0 <= self.atoms <= MAX_ATOMS:
            raise ConfigError(f"--atoms (1 to {MAX_ATOMS}) is the size of a noise codebook: it needs "
                              "--noise-space codebook, which needs it")
        if self.search == "exhaustive" and self.interface != "handle" and self.noise_space == "continuous":
            raise ConfigError("--search exhaustive enumerates a finite set of schedules: continuous noise needs "
                              "--search cem (or ppo)")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TaskEvaluation:
    """A task and where its checkpoint is evaluated: what every route-control rollout runs on and is labelled by."""

    task: Task
    evaluation: Evaluation

    def outcomes(self, state) -> list[str]:
        return self.task.outcomes(state)

    def success(self, state) -> np.ndarray:
        return self.task.success(state)

    @property
    def labels(self) -> tuple[str, ...]:
        labels = self.task.outcome_labels
        if labels is None:
            raise ConfigError(f"task '{self.task.name}' has no finite set of {self.task.outcome_name}s: give --targets")
        return tuple(labels)

    @property
    def histogram_column(self) -> str:
        """The column of a table's per-target histogram of test outcomes ('test_routes' on Avoiding)."""
        return f"test_{self.task.outcome_name}s"


@dataclass(frozen=True)
class Plans:
    """S open-loop schedules: the handle of each slot (-1: drawn) and its initial source noise (None: drawn)."""

    handles: np.ndarray  # (S, slots) int
    noise: np.ndarray | None = None  # (S, slots, d) float

    def __len__(self) -> int:
        return len(self.handles)

    def take(self, idx) -> Plans:
        idx = np.asarray(idx, dtype=np.int64)
        return Plans(self.handles[idx], None if self.noise is None else self.noise[idx])

    @staticmethod
    def concatenate(plans: list[Plans]) -> Plans:
        noise = None if plans[0].noise is None else np.concatenate([p.noise for p in plans])
        return Plans(np.concatenate([p.handles for p in plans]), noise)


@dataclass(frozen=True)
class Steering:
    """What a schedule sets at its calls (see the module docstring): the handle, the noise or both, the
    noise as codebook atoms or continuous vectors."""

    interface: str
    noise_space: str
    n_handles: int  # K
    noise_dim: int  # the policy's initial_noise_dim
    atoms: np.ndarray | None  # (M, noise_dim): the codebook

    @property
    def categorical(self) -> bool:
        return self.interface == "handle" or self.noise_space == "codebook"

    @property
    def n_options(self) -> int:
        """Choices per slot of a categorical space."""
        if self.interface == "handle":
            return self.n_handles
        m = len(self.atoms)
        return m if self.interface == "noise" else self.n_handles * m

    def option_plans(self, options: np.ndarray) -> Plans:
        """Plans of categorical schedules (S, slots): handles, atom indices or (handle, atom) pair indices."""
        options = np.asarray(options, dtype=np.int64)
        if self.interface == "handle":
            return Plans(options)
        m = len(self.atoms)
        if self.interface == "noise":
            return Plans(np.full_like(options, -1), self.atoms[options])
        return Plans(options // m, self.atoms[options % m])

    def option_text(self, options: np.ndarray) -> str:
        """The `schedule` column of a categorical schedule: digits per slot, `handle:atom` pairs for `both`."""
        options = [int(o) for o in options]
        if self.interface == "both":
            m = len(self.atoms)
            return ",".join(f"{o // m}:{o % m}" for o in options)
        return "".join(map(str, options)) if self.n_options <= 10 else ",".join(map(str, options))

    def parse_options(self, text: str) -> np.ndarray:
        """The options of a categorical schedule from its `schedule` text (option_text's inverse)."""
        if self.interface == "both":
            m = len(self.atoms)
            return np.array([int(h) * m + int(a) for h, a in (p.split(":") for p in text.split(","))], dtype=np.int64)
        parts = text.split(",") if "," in text else list(text)
        return np.array([int(p) for p in parts], dtype=np.int64)

    def plan_text(self, handles: np.ndarray) -> str:
        """The `schedule` column of a continuous schedule (its vectors are in `noise_schedule`)."""
        if self.interface == "both":
            return "".join(map(str, handles)) + " + continuous noise"
        return "continuous noise"


def steering_for(ck: Checkpoint, cfg: ControlConfig) -> Steering:
    """The run's steering: a codebook's atoms are drawn here, from the named stream of the run's seed."""
    policy = ck.policy
    if cfg.interface in ("handle", "both") and not policy.has_handles:
        raise ConfigError(f"method '{ck.cfg.method}' has no handles: --interface {cfg.interface} does not apply "
                          "(use --interface noise, or omit it for the free-sampling baseline)")
    d = int(policy.initial_noise_dim)
    atoms = None
    if cfg.interface != "handle" and cfg.noise_space == "codebook":
        atoms = rng.normal(cfg.seed, np.arange(cfg.atoms), 0, "control/noise-atoms", d)
    return Steering(cfg.interface, cfg.noise_space, policy.n_handles, d, atoms)


def parse_targets(text: str, task: Task) -> tuple[str, ...]:
    """'all' (the task's outcome labels) or a comma list of them (any labels where the set is not finite)."""
    labels = task.outcome_labels
    if text.strip() == "all":
        if labels is None:
            raise ConfigError(f"--targets all: task '{task.name}' has no finite set of {task.outcome_name}s; list the "
                              "targets")
        return tuple(labels)
    targets = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in targets if labels is not None and t not in labels]
    if bad or not targets:
        more = ", ..." if labels is not None and len(labels) > 30 else ""
        shown = "" if labels is None else f" (choose from {', '.join(labels[:30])}{more})"
        raise ConfigError(f"--targets: unknown {task.outcome_name}(s) {', '.join(bad) or '(none given)'}{shown}, "
                          "or 'all'")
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


def _per_call(plans: Plans, rows_schedule: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(calls, rows) handles and (calls, rows, d) noise of batch rows running the plans rows_schedule."""
    handles = np.repeat(plans.handles, every, axis=1)[rows_schedule].T
    if plans.noise is None:
        return handles, None
    return handles, np.repeat(plans.noise, every, axis=1)[rows_schedule].transpose(1, 0, 2)


def fixed_draws(source_noise: str, interface: str, tail_noise: str | None = None) -> tuple[bool, bool, bool]:
    """(zero_noise, fixed_handle_draw, fixed_tail) of a run's rollouts: with `--source-noise zero` every draw its
    schedule does not set takes a fixed value, at the slots' calls and (`tail_noise`, by default the same as
    `source_noise`) at the calls after the last slot."""
    zero = source_noise == "zero"
    return zero and interface == "handle", zero and interface == "noise", (tail_noise or source_noise) == "zero"


def rollout_schedules(ck: Checkpoint, bench: TaskEvaluation, seed: int, schedules: np.ndarray | Plans,
                      episodes: np.ndarray, every: int, zero_noise: bool = False,
                      fixed_handle_draw: bool = False, fixed_tail: bool = False) -> pd.DataFrame:
    """Every schedule (handles (S, slots), or Plans) on every stream episode, one batch: rows (schedule,
    episode, route, success)."""
    plans = schedules if isinstance(schedules, Plans) else Plans(np.asarray(schedules, dtype=np.int64))
    n_s, n_e = len(plans), len(episodes)
    # a schedule drawn twice (a converging CEM) is rolled out once: its rollouts are a function of it and the stream
    key = plans.handles.astype(np.float64)
    if plans.noise is not None:
        key = np.concatenate([key, plans.noise.reshape(n_s, -1)], axis=1)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    unique = plans.take(first)
    rows_unique = np.repeat(np.arange(len(unique)), n_e)
    handles, noise = _per_call(unique, rows_unique, every)
    free = (unique.handles < 0).all() and unique.noise is None
    plan = None if free else OpenLoopSchedule(handles, zero_noise, noise, fixed_handle_draw, fixed_tail)  # free: deploy
    sim = bench.evaluation.make()
    try:
        runner = Rollouts(ck, seed, sim)
        state = runner.run(runner.initial(np.tile(episodes, len(unique))), schedule=plan)
    finally:
        sim.close()
    at = (np.repeat(inverse.reshape(-1), n_e) * n_e + np.tile(np.arange(n_e), n_s))
    outcomes = np.array(bench.outcomes(state.env), dtype=object)
    return pd.DataFrame({"schedule": np.repeat(np.arange(n_s), n_e), "episode": np.tile(episodes, n_s),
                         "route": outcomes[at], "success": np.asarray(bench.success(state.env))[at]})


def schedule_paths(ck: Checkpoint, bench: TaskEvaluation, seed: int, schedules: np.ndarray | Plans,
                   episodes: np.ndarray, every: int, zero_noise: bool = False,
                   fixed_handle_draw: bool = False, fixed_tail: bool = False) -> list[dict]:
    """Rollout i of schedule i on stream episode i, logged: its path (the position part of the observation at
    the start, then after each step), the handle that produced each step's action and the path indices of the
    slot decisions.

    Rollouts are batch-invariant, so these rows equal the same rows inside `rollout_schedules`."""
    plans = schedules if isinstance(schedules, Plans) else Plans(np.asarray(schedules, dtype=np.int64))
    handles, noise = _per_call(plans, np.arange(len(plans)), every)
    sim = bench.evaluation.make()
    try:
        runner = Rollouts(ck, seed, sim)
        state = runner.initial(np.asarray(episodes))
        position = sim.POSITION
        start = state.history[:, -1, position].copy()
        steps, calls = StepLog(), CallLog()
        runner.run(state, schedule=OpenLoopSchedule(handles, zero_noise, noise, fixed_handle_draw, fixed_tail),
                   steps_log=steps, calls_log=calls)
    finally:
        sim.close()
    traj = per_row(steps, len(episodes))
    row, step, call = (np.concatenate(x) for x in (calls.row, calls.step, calls.call))
    handle = np.concatenate(calls.handle)
    out = []
    for i in range(len(episodes)):
        mine = row == i
        path = np.vstack([start[i], traj[i][:, position]])
        # step j (path segment j -> j + 1) executes the chunk of the last call made at or before it
        made = np.searchsorted(step[mine], np.arange(len(path) - 1), side="right") - 1
        decided = (call[mine] % every == 0) & (call[mine] < plans.handles.shape[1] * every)
        out.append({"path": path.astype(np.float32).reshape(-1).tolist(),
                    "path_handle": handle[mine][made].tolist(),
                    "path_decisions": step[mine][decided].tolist()})
    return out


def _reached(outcomes: pd.DataFrame, target: str) -> pd.Series:
    return (outcomes.route == target) & outcomes.success


@dataclass
class SearchResult:
    """Every candidate a search rolled out (`plans`, their categorical options where the space has them) and,
    per target, the (candidate, fit success) pairs in the order the search would meet them."""

    plans: Plans
    options: np.ndarray | None  # (C, slots)
    history: dict[str, list[tuple[int, float]]]

    def best(self, target: str, budget: int | None = None) -> tuple[int, float]:
        """The candidate chosen from the target's first `budget` candidates: the highest fit success, ties to
        the lowest candidate index (the search's own tie rule)."""
        seen = self.history[target][:budget]
        top = max(fit for _, fit in seen)
        return min(c for c, fit in seen if fit == top), top


def budgets(total: int) -> list[int]:
    """1, 2, 4, ... below total, then total: the best-of-N curve's candidate counts."""
    out = [n for n in (2 ** i for i in range(total.bit_length())) if n < total]
    return out + [total]


def _outcome_rates(outcomes: pd.DataFrame, targets: tuple[str, ...], ids: np.ndarray) -> np.ndarray:
    """(targets, len(ids)) fit success of candidates `ids` for every target."""
    by = outcomes.schedule
    return np.stack([_reached(outcomes, t).groupby(by).mean().reindex(ids).to_numpy() for t in targets])


def _exhaustive(ck: Checkpoint, cfg: ControlConfig, bench: TaskEvaluation, steering: Steering,
                fit: np.ndarray) -> SearchResult:
    n = steering.n_options
    if n ** cfg.slots > MAX_EXHAUSTIVE:
        raise ConfigError(f"--search exhaustive: {n}^{cfg.slots} schedules is too many (at most {MAX_EXHAUSTIVE}); "
                          "use --search cem")
    options = np.array(list(itertools.product(range(n), repeat=cfg.slots)), dtype=np.int64)
    plans = steering.option_plans(options)
    fixed = fixed_draws(cfg.source_noise, cfg.interface)
    outcomes = rollout_schedules(ck, bench, cfg.seed, plans, fit, cfg.every, *fixed)
    rates = _outcome_rates(outcomes, cfg.targets, np.arange(len(options)))
    # the order a budget of N candidates meets them: a keyed random permutation, the same for every target
    order = np.argsort(rng.uniform(cfg.seed, np.arange(len(options)), 0, "control/exhaustive-order", 1)[:, 0],
                       kind="stable")
    history = {t: [(int(c), float(rates[i, c])) for c in order] for i, t in enumerate(cfg.targets)}
    return SearchResult(plans, options, history)


def _cem(ck: Checkpoint, cfg: ControlConfig, bench: TaskEvaluation, steering: Steering, fit: np.ndarray
         ) -> SearchResult:
    """The cross-entropy method per target: categorical distributions per slot over the options, or Gaussians
    over the slot noise vectors (with `both`, over the handles and the noise together)."""
    slots, d, fixed = cfg.slots, steering.noise_dim, fixed_draws(cfg.source_noise, cfg.interface)
    n_cat = steering.n_options if steering.categorical else (steering.n_handles if cfg.interface == "both" else 0)
    probs = {t: np.full((slots, n_cat), 1.0 / n_cat) for t in cfg.targets} if n_cat else {}
    mean = {t: np.zeros((slots, d)) for t in cfg.targets}
    sd = {t: np.ones((slots, d)) for t in cfg.targets}
    drawn_plans, drawn_options, history = [], [], {t: [] for t in cfg.targets}
    for it in range(cfg.iterations):
        options, noise = [], []
        for ti, target in enumerate(cfg.targets):
            if n_cat:
                u = rng.uniform(cfg.seed, np.arange(cfg.population), it, f"control/cem/{ti}", slots)
                cdf = np.cumsum(probs[target], axis=1)
                options.append(np.minimum((u[:, :, None] > cdf[None]).sum(-1), n_cat - 1))
            if not steering.categorical:
                z = rng.normal(cfg.seed, np.arange(cfg.population), it, f"control/cem-noise/{ti}", slots * d)
                noise.append(np.clip(mean[target] + sd[target] * z.reshape(-1, slots, d), -NOISE_BOUND, NOISE_BOUND))
        if steering.categorical:
            opts = np.concatenate(options)
            plans = steering.option_plans(opts)
            drawn_options.append(opts)
        else:
            handles = np.concatenate(options) if n_cat else np.full((len(cfg.targets) * cfg.population, slots), -1)
            plans = Plans(handles, np.concatenate(noise))
        outcomes = rollout_schedules(ck, bench, cfg.seed, plans, fit, cfg.every, *fixed)
        first = sum(len(p) for p in drawn_plans)
        drawn_plans.append(plans)
        for ti, target in enumerate(cfg.targets):
            ids = np.arange(ti * cfg.population, (ti + 1) * cfg.population)
            rate = _outcome_rates(outcomes, (target,), ids)[0]
            history[target] += [(first + int(i), float(r)) for i, r in zip(ids, rate, strict=True)]
            elites = np.argsort(-rate, kind="stable")[: cfg.elites]
            s = cfg.smoothing
            if n_cat:
                chosen = plans.take(ids[elites])
                picked = drawn_options[-1][ids[elites]] if steering.categorical else chosen.handles
                freq = np.stack([np.bincount(picked[:, k], minlength=n_cat) / cfg.elites for k in range(slots)])
                probs[target] = s * freq + (1 - s) * probs[target]
            if not steering.categorical:
                elite_noise = plans.noise[ids[elites]]
                mean[target] = s * elite_noise.mean(0) + (1 - s) * mean[target]
                sd[target] = s * elite_noise.std(0) + (1 - s) * sd[target]
    options = np.concatenate(drawn_options) if steering.categorical else None
    return SearchResult(Plans.concatenate(drawn_plans), options, history)


def _check_search_size(cfg: ControlConfig, steering: Steering, horizon: int) -> None:
    """Refuse, before any rollout, a search whose rollouts x horizon exceed MAX_SEARCH_STEPS."""
    n_fit = cfg.fit_episodes[1] - cfg.fit_episodes[0]
    if cfg.search == "exhaustive":
        schedules, what = steering.n_options ** cfg.slots, f"{steering.n_options}^{cfg.slots} schedules"
    else:
        schedules, what = cfg.population * cfg.iterations, f"{cfg.population} x {cfg.iterations} CEM candidates"
    steps = schedules * n_fit * horizon
    if schedules <= MAX_EXHAUSTIVE and steps > MAX_SEARCH_STEPS:
        raise ConfigError(f"--search {cfg.search}: {what} on {n_fit} fit episodes of up to {horizon} steps is "
                          f"{steps:.3g} env steps, over the limit of {MAX_SEARCH_STEPS:.3g}; use fewer --fit-episodes "
                          "or --slots, or split the fit range over several runs")


def control(ck: Checkpoint, cfg: ControlConfig, bench: TaskEvaluation) -> pd.DataFrame:
    """One row per target: chosen schedule, fit and test success, free baseline, test route histogram, the
    per-stream outcomes and the best-of-N curve."""
    steering = steering_for(ck, cfg)
    fixed = fixed_draws(cfg.source_noise, cfg.interface)
    _check_search_size(cfg, steering, bench.evaluation.horizon or bench.task.horizon)
    fit = np.arange(*cfg.fit_episodes)
    test = np.arange(*cfg.test_episodes)
    result = (_exhaustive if cfg.search == "exhaustive" else _cem)(ck, cfg, bench, steering, fit)
    total = len(result.history[cfg.targets[0]])
    curve = budgets(total)
    chosen = {t: result.best(t) for t in cfg.targets}
    per_budget = {t: [result.best(t, n) for n in curve] for t in cfg.targets}
    # every candidate some budget chooses is rolled out once on the test streams; the full budget's is the row's
    tested_ids = sorted({c for t in cfg.targets for c, _ in per_budget[t]})
    tested = rollout_schedules(ck, bench, cfg.seed, result.plans.take(tested_ids), test, cfg.every, *fixed)
    tested["candidate"] = np.asarray(tested_ids)[tested.schedule.to_numpy()]
    free = _free_rollouts(ck, cfg, bench)
    hits_of = {t: _hits(tested, t) for t in cfg.targets}
    shown_rows = [(i, t, int(hits_of[t][chosen[t][0]].idxmax())) for i, t in enumerate(cfg.targets)
                  if hits_of[t][chosen[t][0]].any()]
    paths = dict(zip([i for i, _, _ in shown_rows], schedule_paths(
        ck, bench, cfg.seed, result.plans.take([chosen[t][0] for _, t, _ in shown_rows]),
        np.array([e for _, _, e in shown_rows]), cfg.every, *fixed), strict=True)
                 ) if shown_rows else {}
    shown_episode = {i: e for i, _, e in shown_rows}
    atoms = None if steering.atoms is None else steering.atoms.astype(np.float64).reshape(-1).tolist()
    rows = []
    for i, target in enumerate(cfg.targets):
        best, fit_success = chosen[target]
        plan = result.plans.take([best])
        mine = tested[tested.candidate == best].sort_values("episode")
        text = (steering.option_text(result.options[best]) if steering.categorical
                else steering.plan_text(plan.handles[0]))
        rows.append({"target": target, "schedule": text, "fit_success": fit_success,
                     "test_success": float(_reached(mine, target).mean()), "free_success": float(free[target].mean()),
                     bench.histogram_column: mine.route.value_counts().to_json(), "fit_episodes": len(fit),
                     "test_episodes": len(test), "search": cfg.search, "every": cfg.every, "slots": cfg.slots,
                     "source_noise": cfg.source_noise, "tail_noise": cfg.source_noise, "interface": cfg.interface,
                     "noise_space": cfg.noise_space, "atoms": cfg.atoms,
                     **({"path_episode": shown_episode[i], **paths[i]} if i in paths else NO_PATH),
                     "handle_schedule": plan.handles[0].tolist(),
                     "noise_schedule": None if plan.noise is None else plan.noise[0].reshape(-1).tolist(),
                     "noise_atoms": atoms,
                     "test_hits": _reached(mine, target).tolist(), "free_hits": free[target].tolist(),
                     "budget_candidates": curve, "budget_fit_success": [f for _, f in per_budget[target]],
                     "budget_test_success": [float(hits_of[target][c].mean()) for c, _ in per_budget[target]]})
    return pd.DataFrame(rows)


def _hits(tested: pd.DataFrame, target: str) -> dict[int, pd.Series]:
    """Per tested candidate, whether each test stream (in stream order, indexed by episode) reached the target."""
    ok = tested.assign(hit=_reached(tested, target)).sort_values(["candidate", "episode"])
    return {int(c): g.set_index("episode").hit for c, g in ok.groupby("candidate")}


def _free_rollouts(ck: Checkpoint, cfg: ControlConfig, bench: TaskEvaluation) -> dict[str, np.ndarray]:
    """Per target, whether free sampling ended successfully on it on each test stream (stream order)."""
    free = rollout_schedules(ck, bench, cfg.seed, np.full((1, cfg.slots), -1), np.arange(*cfg.test_episodes),
                             cfg.every).sort_values("episode")
    return {t: _reached(free, t).to_numpy() for t in cfg.targets}


def free_baseline(ck: Checkpoint, cfg: ControlConfig, bench: TaskEvaluation) -> pd.DataFrame:
    """Methods without handles and no steering interface: only the free-sampling rate of each target."""
    free = _free_rollouts(ck, cfg, bench)
    n_test = cfg.test_episodes[1] - cfg.test_episodes[0]
    return pd.DataFrame([{"target": t, "schedule": "", "fit_success": np.nan, "test_success": np.nan,
                          "free_success": float(free[t].mean()), bench.histogram_column: "", "fit_episodes": 0,
                          "test_episodes": n_test, "search": "none", "every": cfg.every, "slots": cfg.slots,
                          "source_noise": "stream", "tail_noise": "stream", "interface": "none", "noise_space": "",
                          "atoms": 0, **NO_PATH,
                          "handle_schedule": None, "noise_schedule": None, "noise_atoms": None, "test_hits": None,
                          "free_hits": free[t].tolist(), "budget_candidates": None, "budget_fit_success": None,
                          "budget_test_success": None} for t in cfg.targets])


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and np.isnan(value))


def row_plans(row) -> Plans:
    """The schedule a control table's row chose, as Plans of one (tables made before `handle_schedule` name
    the handles in `schedule` alone)."""
    handles = getattr(row, "handle_schedule", None)
    handles = np.asarray([int(c) for c in row.schedule] if _missing(handles) else handles, dtype=np.int64)[None]
    noise = getattr(row, "noise_schedule", None)
    if _missing(noise):
        return Plans(handles)
    return Plans(handles, np.asarray(noise, dtype=np.float64).reshape(1, handles.shape[1], -1))
