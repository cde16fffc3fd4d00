"""Any gymnasium environment with a dataset as a task (`--task gym`), and the base of task plugins built on one.

What it takes (the run config's [gym] section, or a subclass's `spec`): a gymnasium env id whose
observations are state vectors (a Box, or a dict of them read at one key) and whose actions are a Box; a
dataset folder, a LeRobotDataset (v3 or v2 layout: `meta/info.json`, `data/**/*.parquet`, read with
pyarrow; no Hub access, no videos) or a Minari dataset (tasks/datasets.py); and the outcome labeller as
"module:function", a function of one episode's `Trajectory` returning a short label (the route, the
fork, the strategy: what the same-prefix protocol compares between branches and control targets).

    slfm train --task gym --set gym.env_id=Pendulum-v1 --set gym.dataset=pendulum-demos \\
        --set gym.labeller=my_labels:swing_direction

Evaluation: a batch of episodes, each its own env of a pool; episode e resets with seed first_seed + e
(DEFAULT_FIRST_SEED unless --first-seed: seeds no dataset of the harness records from), so all of an
episode's randomness is the env's own generator, seeded by its reset. An episode ends when the env
terminates or truncates it, or after the horizon (gym.max_steps, else the env's registered
max_episode_steps). Success: the last info's `is_success` where the env reports one, else whether the
env terminated the episode itself (reached a terminal state) before the horizon.

Snapshot/restore: a general env's state cannot be read back, so a state row holds the reset seed and the
actions applied so far (and the trajectory, for the labeller); restore rebuilds an env by replaying them
from its reset (envs are deterministic given the seed: the contract test checks it), reusing the live env
when it is the row's own (sim_id and steps match), as tasks/pusht.py does.
"""

from __future__ import annotations

import importlib
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import DataError, Dataset, episodes_to_dataset
from slfm_cli.core.tables import FLOAT, INT
from slfm_cli.core.task_contract import BatchState, Evaluation, Task, moving_rows, refuse_options

DEFAULT_FIRST_SEED = 100_000
MAX_LABEL_CHARS = 64
MAX_HORIZON = 100_000


@dataclass(frozen=True)
class Trajectory:
    """One episode as the labeller sees it."""

    observations: np.ndarray  # (T + 1, obs_dim): the reset's observation, then one after every step
    actions: np.ndarray  # (T, act_dim)
    rewards: np.ndarray | None  # (T,); None for a dataset episode
    info: dict  # the last step's info (the reset's before the first step; {} for a dataset episode)
    terminated: bool
    truncated: bool


@dataclass(frozen=True)
class GymSpec:
    """Which env, which demonstrations, which labeller (the fields of config.GymConfig)."""

    env_id: str
    dataset: str
    labeller: str
    format: str = "auto"
    max_steps: int = 0
    obs_key: str = ""
    action_key: str = ""

    @classmethod
    def from_config(cls, cfg: RunConfig) -> GymSpec:
        g = cfg.gym
        missing = [f"gym.{k}" for k in ("env_id", "dataset", "labeller") if not getattr(g, k)]
        if missing:
            raise ConfigError(f"task 'gym' needs {', '.join(missing)} (e.g. --set gym.env_id=Pendulum-v1)")
        return cls(env_id=g.env_id, dataset=g.dataset, labeller=g.labeller, format=g.format,
                   max_steps=g.max_steps, obs_key=g.obs_key, action_key=g.action_key)


def load_function(path: str, what: str) -> Callable:
    """The function named "module:function" (ConfigError naming it where it cannot be imported)."""
    module, sep, name = path.partition(":")
    if not sep or not module or not name:
        raise ConfigError(f"{what} must be given as module:function, got '{path}'")
    try:
        fn = getattr(importlib.import_module(module), name)
    except ImportError as exc:
        raise ConfigError(f"{what} '{path}': cannot import {module} ({exc})") from None
    except AttributeError:
        raise ConfigError(f"{what} '{path}': module {module} has no '{name}'") from None
    if not callable(fn):
        raise ConfigError(f"{what} '{path}' is not a function")
    return fn


def make_env(env_id: str, max_steps: int = 0):
    """gymnasium.make(env_id) with the horizon as its time limit, without the passive env checker (it warns once
    per process, about nothing a rollout depends on)."""
    import gymnasium as gym

    kwargs = {"max_episode_steps": max_steps} if max_steps else {}
    try:
        return gym.make(env_id, disable_env_checker=True, **kwargs)
    except gym.error.Error as exc:
        raise ConfigError(f"gymnasium env '{env_id}': {str(exc).splitlines()[0]}") from None
    except ImportError as exc:
        raise ConfigError(f"gymnasium env '{env_id}': {exc}") from None


def state_vector(obs, key: str) -> np.ndarray:
    """A flat float64 observation from a Box observation, or from a dict observation at `key` ("observation")."""
    if isinstance(obs, dict):
        obs = obs[key or "observation"]
    return np.asarray(obs, dtype=np.float64).reshape(-1)


@dataclass(frozen=True)
class EnvShape:
    obs_dim: int
    act_dim: int
    horizon: int
    low: np.ndarray
    high: np.ndarray


def env_shape(spec: GymSpec) -> EnvShape:
    """The observation and action sizes and horizon of the env a spec names (ConfigError where it is no state
    task: an image observation, a discrete action space, no horizon)."""
    import gymnasium as gym

    env = make_env(spec.env_id, spec.max_steps)
    try:
        obs_space, act_space = env.observation_space, env.action_space
        if isinstance(obs_space, gym.spaces.Dict):
            key = spec.obs_key or "observation"
            if key not in obs_space.spaces:
                raise ConfigError(f"{spec.env_id}'s dict observation has no '{key}' (keys: {', '.join(obs_space)}): "
                                  "set gym.obs_key")
            obs_space = obs_space[key]
        if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
            raise ConfigError(f"{spec.env_id}: state observations (a 1-d Box) expected, got {obs_space}")
        if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
            raise ConfigError(f"{spec.env_id}: continuous actions (a 1-d Box) expected, got {act_space}")
        horizon = spec.max_steps or (env.spec.max_episode_steps if env.spec is not None else None) or 0
        if not 1 <= horizon <= MAX_HORIZON:
            raise ConfigError(f"{spec.env_id} registers no episode limit: set gym.max_steps (1..{MAX_HORIZON})")
        return EnvShape(obs_space.shape[0], act_space.shape[0], int(horizon),
                        np.asarray(act_space.low, np.float64), np.asarray(act_space.high, np.float64))
    finally:
        env.close()


# -- the batched simulator ---------------------------------------------------------------------------------

@dataclass
class GymState(BatchState):
    """Everything needed to continue a batch of gymnasium episodes bit for bit; axis 0 is the batch."""

    reset_seed: np.ndarray  # (n,) int64
    actions: np.ndarray  # (n, horizon, act_dim) the actions applied so far
    observations: np.ndarray  # (n, horizon + 1, obs_dim) the reset's observation, then one per step
    rewards: np.ndarray  # (n, horizon)
    steps: np.ndarray  # (n,) int64
    done: np.ndarray  # (n,) bool
    terminated: np.ndarray  # (n,) bool
    truncated: np.ndarray  # (n,) bool
    success: np.ndarray  # (n,) bool
    info: np.ndarray  # (n,) object: the last info dict
    sim_id: np.ndarray  # (n,) int64, the env that held the row when it was taken


    @property
    def returns(self) -> np.ndarray:
        return self.rewards.sum(1)

    def trajectory(self, row: int) -> Trajectory:
        t = int(self.steps[row])
        return Trajectory(observations=self.observations[row, :t + 1].copy(), actions=self.actions[row, :t].copy(),
                          rewards=self.rewards[row, :t].copy(), info=dict(self.info[row]),
                          terminated=bool(self.terminated[row]), truncated=bool(self.truncated[row]))


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray
    done: np.ndarray
    success: np.ndarray
    steps: np.ndarray


_SIM_IDS = itertools.count()  # process-wide, so a row's id names one env and its history


class GymSimulator:
    """A batch of episodes of one gymnasium env advanced together; finished episodes stay frozen."""

    def __init__(self, spec: GymSpec, first_seed: int = DEFAULT_FIRST_SEED, position: slice | None = None):
        self.spec, self.first_seed = spec, int(first_seed)
        self.shape = env_shape(spec)
        self.horizon = self.shape.horizon
        self.POSITION = position if position is not None else slice(0, min(2, self.shape.obs_dim))
        self.name = spec.env_id
        self._pool: dict[int, Any] = {}
        self._state = self._empty(0)
        self.replayed_steps = 0  # env steps spent rebuilding envs (restore cost)

    def _empty(self, n: int) -> GymState:
        h, s = self.horizon, self.shape
        return GymState(reset_seed=np.zeros(n, dtype=np.int64), actions=np.zeros((n, h, s.act_dim)),
                        observations=np.zeros((n, h + 1, s.obs_dim)), rewards=np.zeros((n, h)),
                        steps=np.zeros(n, dtype=np.int64), done=np.zeros(n, dtype=bool),
                        terminated=np.zeros(n, dtype=bool), truncated=np.zeros(n, dtype=bool),
                        success=np.zeros(n, dtype=bool), info=np.empty(n, dtype=object),
                        sim_id=np.full(n, -1, dtype=np.int64))

    def _reset(self, seed: int):
        env = make_env(self.spec.env_id, self.horizon)
        obs, info = env.reset(seed=int(seed))
        env._slfm_steps = 0
        return env, state_vector(obs, self.spec.obs_key), info

    def initial_state(self, episodes) -> GymState:
        """Fresh episodes; episode e resets with seed first_seed + e."""
        seeds = self.first_seed + np.asarray(episodes, dtype=np.int64)
        state = self._empty(len(seeds))
        state.reset_seed[:] = seeds
        for r, seed in enumerate(seeds):
            env, obs, info = self._reset(int(seed))
            self._check_obs(obs)
            state.observations[r, 0], state.info[r] = obs, info
            state.success[r] = bool(info.get("is_success", False))
            state.sim_id[r] = sid = next(_SIM_IDS)
            self._pool[sid] = env  # claimed by the restore that starts these episodes
        return state

    def _check_obs(self, obs: np.ndarray) -> None:
        if obs.shape != (self.shape.obs_dim,):
            raise DataError(f"{self.spec.env_id} returned an observation of {obs.size} numbers; its observation "
                            f"space has {self.shape.obs_dim}")

    def snapshot(self) -> GymState:
        return self._state.copy()

    def restore(self, state: GymState) -> None:
        state = state.copy()
        pool: dict[int, Any] = {}
        for r in range(len(state)):
            sid = int(state.sim_id[r])
            env = self._pool.get(sid)
            if env is not None and sid not in pool and getattr(env, "_slfm_steps", -1) == state.steps[r]:
                pool[sid] = env
                continue
            env, _, _ = self._reset(int(state.reset_seed[r]))
            for t in range(int(state.steps[r])):
                env.step(state.actions[r, t])
            env._slfm_steps = int(state.steps[r])
            self.replayed_steps += int(state.steps[r])
            state.sim_id[r] = sid = next(_SIM_IDS)
            pool[sid] = env
        for sid, env in self._pool.items():
            if sid not in pool:
                env.close()
        self._pool, self._state = pool, state

    def observation(self) -> np.ndarray:
        s = self._state
        return s.observations[np.arange(len(s)), s.steps].copy()

    def live(self) -> np.ndarray:
        return ~self._state.done

    def steps(self) -> np.ndarray:
        return self._state.steps.copy()

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """One env step of every live row whose `active` is true (the others neither move nor count a step)."""
        actions = np.asarray(actions, dtype=np.float64)
        s = self._state
        if actions.shape != (len(s), self.shape.act_dim):
            raise ValueError(f"actions must have shape ({len(s)}, {self.shape.act_dim}), got {actions.shape}")
        rows = moving_rows(actions, s.done, active, "actions")
        for r in rows:
            env = self._pool[int(s.sim_id[r])]
            obs, reward, terminated, truncated, info = env.step(actions[r])
            env._slfm_steps += 1
            t = s.steps[r]
            obs = state_vector(obs, self.spec.obs_key)
            self._check_obs(obs)
            s.actions[r, t], s.rewards[r, t], s.observations[r, t + 1] = actions[r], float(reward), obs
            s.steps[r] = t + 1
            s.terminated[r], s.truncated[r], s.info[r] = bool(terminated), bool(truncated), info
            s.done[r] = terminated or truncated or s.steps[r] >= self.horizon
            s.success[r] = bool(info["is_success"]) if "is_success" in info else bool(terminated)
        return StepResult(obs=self.observation(), done=s.done.copy(), success=s.success.copy(), steps=s.steps.copy())

    def state(self) -> GymState:
        """The current state (not a copy: read only)."""
        return self._state

    def close(self) -> None:
        for env in self._pool.values():
            env.close()
        self._pool = {}


# -- the task --------------------------------------------------------------------------------------------

class GymTask(Task):
    """A gymnasium env with a dataset and a labeller; configured by the run config's [gym] section, or by a
    subclass that sets `spec` (a task plugin, e.g. examples/slfm-forks)."""

    name = "gym"
    label = "gymnasium"
    outcome_name = "outcome"
    outcome_labels = None
    metrics = ("return",)
    episode_schema = {"reset_seed": INT, "return": FLOAT}
    spec: GymSpec | None = None  # a plugin's fixed spec; None: the run config's [gym]
    action_padding = "edge"  # a chunk running past an episode's end repeats its last action ("zero": zeros)
    position: slice | None = None  # the observation entries paths and separations measure (None: the first two)

    def __init__(self):
        self._labeller: Callable | None = None
        self._shape: EnvShape | None = None
        if type(self).spec is not None:
            self.bind(type(self).spec)

    # -- configuration ---------------------------------------------------------------------------------
    def bind(self, spec: GymSpec) -> GymTask:
        """This task on `spec`: its observation and action sizes from the env, its labeller imported."""
        if self._shape is None or spec != self.spec:
            self._shape, self._labeller = env_shape(spec), load_function(spec.labeller, "the outcome labeller")
            self.spec = spec
            self.obs_dim, self.act_dim, self.horizon = self._shape.obs_dim, self._shape.act_dim, self._shape.horizon
        return self

    def configure(self, cfg: RunConfig) -> GymTask:
        """Bound to cfg's [gym] section (a plugin's fixed spec stays: it refuses a [gym] section naming another)."""
        if type(self).spec is not None:
            given = GymSpec.from_config(cfg) if cfg.gym.env_id else None
            if given is not None and given != type(self).spec:
                raise ConfigError(f"task '{self.name}' fixes its env, dataset and labeller: drop the [gym] section")
            return self
        return self.bind(GymSpec.from_config(cfg))

    def _require_bound(self) -> GymSpec:
        if self.spec is None or self._labeller is None:
            raise ConfigError(f"task '{self.name}' is not configured: it needs a run config's [gym] section")
        return self.spec

    # -- training --------------------------------------------------------------------------------------
    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        self.configure(cfg)
        if cfg.env.backend != "auto":
            raise ConfigError(f"task '{self.name}' runs on its gymnasium env only (env.backend = "
                              f"'{cfg.env.backend}'; leave it 'auto')")
        if cfg.data.source != "real":
            raise ConfigError(f"task '{self.name}' reads its dataset folder (gym.dataset); data.source must stay "
                              f"'real', got '{cfg.data.source}'")
        return cfg

    def dataset_folder(self, data_root: Path | None) -> Path:
        from tasks.data_root import resolve_data_root

        folder = Path(self._require_bound().dataset).expanduser()
        return folder if folder.is_absolute() else resolve_data_root(data_root) / folder

    def episodes(self, cfg: RunConfig, data_root: Path | None):
        from tasks.datasets import read_episodes

        self.resolve(cfg, data_root)
        spec, folder = self.spec, self.dataset_folder(data_root)
        episodes = read_episodes(folder, spec.format, spec.obs_key, spec.action_key)
        got = (episodes[0].obs.shape[1], episodes[0].actions.shape[1])
        if got != (self.obs_dim, self.act_dim):
            raise DataError(f"{folder}: observations of {got[0]} and actions of {got[1]} numbers; {spec.env_id} has "
                            f"{self.obs_dim} and {self.act_dim}")
        return episodes

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        return episodes_to_dataset(self.episodes(cfg, data_root), cfg.data.obs_history, cfg.data.action_chunk,
                                   pad=self.action_padding)

    # -- evaluation ------------------------------------------------------------------------------------
    def evaluation(self, cfg: RunConfig, options: dict[str, Any], data_root: Path | None) -> Evaluation:
        self.configure(cfg)
        spec = self._require_bound()
        from slfm_cli.core.config import check_seed

        refuse_options(self.name, options, ("first_seed",))
        first_seed = DEFAULT_FIRST_SEED if options.get("first_seed") is None else check_seed(options["first_seed"],
                                                                                             "--first-seed")
        simulators: list[GymSimulator] = []

        def make() -> GymSimulator:
            simulators.append(GymSimulator(spec, first_seed, self.position))
            return simulators[-1]

        def release() -> None:
            while simulators:
                simulators.pop().close()

        from importlib.metadata import version

        return Evaluation(make=make, columns={"backend": spec.env_id}, protocol_columns={"backend": spec.env_id},
                          meta={"env_id": spec.env_id, "labeller": spec.labeller, "first_seed": first_seed,
                                "horizon": self._shape.horizon, "gymnasium": version("gymnasium")},
                          tag="" if first_seed == DEFAULT_FIRST_SEED else f"-t{first_seed}",
                          horizon=self._shape.horizon, release=release)

    def stored_evaluation(self, meta: dict[str, Any], rows) -> dict[str, Any]:
        first_seed = meta.get("first_seed", (meta.get("intervene") or meta.get("control") or {}).get("first_seed"))
        return {} if first_seed is None else {"first_seed": int(first_seed)}

    def outcome_of(self, trajectory: Trajectory) -> str:
        """The labeller's label of one episode, checked to be a short one-line string."""
        self._require_bound()
        try:
            value = self._labeller(trajectory)
        except Exception as exc:  # noqa: BLE001 - a user's function: its failure is one line naming it
            raise DataError(f"the outcome labeller {self.spec.labeller} failed on an episode ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None
        if not isinstance(value, str) or not value or len(value) > MAX_LABEL_CHARS or "\n" in value:
            raise DataError(f"the outcome labeller {self.spec.labeller} returned {value!r}: a non-empty one-line "
                            f"string of at most {MAX_LABEL_CHARS} characters expected")
        return value

    def outcomes(self, state: GymState) -> list[str]:
        return [self.outcome_of(state.trajectory(r)) for r in range(len(state))]

    def success(self, state: GymState) -> np.ndarray:
        return state.success.copy()

    def episode_columns(self, state: GymState, episodes: np.ndarray, evaluation: Evaluation) -> dict[str, Any]:
        return {"reset_seed": state.reset_seed, "success": self.success(state), "steps": state.steps,
                self.outcome_name: self.outcomes(state), "return": state.returns}
