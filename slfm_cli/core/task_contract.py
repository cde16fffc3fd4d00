"""The contract between the harness and a task: what a benchmark implements to be trained on, deployed,
intervened on, controlled, rendered, swept and reported by slfm.

Writing a task
--------------
A task is a subclass of `Task` in any installed package, made known to slfm by an entry point of the
group `slfm.tasks`::

    [project.entry-points."slfm.tasks"]
    forks = "slfm_example_forks:ForksTask"

Once that package is installed, `--task forks` works in `slfm train` and `slfm sweep`; its checkpoints
are deployed (`slfm deploy`), branched at matched states (`slfm intervene`), steered (`slfm control`)
and reported (`slfm report`) by the same code as the built-in tasks, and `slfm tasks` lists it.
`examples/slfm-forks` is a complete example (a gymnasium environment and a LeRobotDataset);
`tasks.gym_task.GymTask` turns any gymnasium environment with a dataset into a task without code.

What a task supplies
--------------------
Training: `name`, `label` (the report's name), `obs_dim` (one observation frame) and `act_dim` (one
action) as class attributes; `defaults()` (config overrides it trains with), `resolve(cfg, data_root)`
(what it decides when a run starts) and `dataset(cfg, data_root)` (its demonstrations as training pairs,
usually `episodes_to_dataset` over its episodes).

Evaluation (a task whose `simulated` is true; the crossing diagnostic samples actions only):
- `evaluation(cfg, options, data_root) -> Evaluation`: where a checkpoint of this task is evaluated,
  from the evaluation options a command was given (`backend`, `first_seed`, ...: refuse those the task
  does not take with a ConfigError naming them). The Evaluation builds the simulator and names the
  identity columns and table-name suffix its tables carry.
- the simulator, a batch of episodes advanced together (`Simulator` below). Every random number it
  uses comes from the stream episode ids it is reset with: episode e always starts alike, alone or
  in a batch, and two copies of a state continue alike under the same actions.
- `outcome_name` and `outcomes(state)`: the outcome label of each episode, the short string the
  same-prefix protocol compares between branches and the control selector targets (Avoiding: the
  route; PushT: the first-contact side); `outcome_labels`, the finite set of labels a successful
  episode can have (a failed one may have a partial label, Avoiding's "01-"; None where the set is
  not finite: control then needs explicit targets); `success(state)`.
- `episode_columns(state)`: the per-episode table's task columns (success, steps, the outcome and
  its own metrics), and `step_columns(frames)`: the per-step table's columns from observation frames.
- `protocol(options) -> ProtocolSetting`: the same-prefix protocol's decision rules (where a matched state is
  taken, as named predicates of the state at a policy call) and its defaults.
- `pair_row(pair)`: one row of the intervention table from a PairContext (a default layout is given).
- `metrics`: the per-episode columns the report averages beside success and outcome entropy.
- optionally a renderer: `scene(evaluation, width, height, camera)` and `drawable(simulator)`.

Tasks keep every random draw on the caller's streams and never touch global random state; a contract
test (tests/test_task_contract.py) runs every registered task through reruns, batch invariance, matched
prefixes, exact controls and label stability.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol, Self

import numpy as np

from .config import ConfigError, RunConfig
from .data import DataError, Dataset

# Evaluation options a command may pass a task (CLI option name: key). A task refuses the keys it does not take.
EVALUATION_OPTIONS = {"--backend": "backend", "--l3-radius": "l3_radius",
                      "--allow-backend-change": "allow_backend_change", "--first-seed": "first_seed"}
# Protocol options the same-prefix protocol passes a task (the generic ones are the protocol's own).
PROTOCOL_OPTIONS = {"--decision": "decision", "--depths": "depths", "--near": "near"}


class StepResult(Protocol):
    obs: np.ndarray  # (n, obs_dim) observation after the step
    steps: np.ndarray  # (n,) env steps taken


class BatchState:
    """The row operations of a dataclass whose every field is an array with the batch on axis 0."""

    def __len__(self) -> int:
        return len(getattr(self, fields(self)[0].name))

    def _map(self, fn) -> Self:
        return type(self)(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def take(self, indices) -> Self:
        """A copy holding the rows at indices (an index array or boolean mask)."""
        return self._map(lambda a: a[np.asarray(indices)].copy())

    def copy(self) -> Self:
        return self._map(np.copy)

    @classmethod
    def concatenate(cls, states: Sequence[Self]) -> Self:
        return cls(**{f.name: np.concatenate([getattr(s, f.name) for s in states]) for f in fields(cls)})


def moving_rows(commands: np.ndarray, done: np.ndarray, active: np.ndarray | None, what: str) -> np.ndarray:
    """The rows a simulator step advances: not done, and active where `active` is given. Their commands must
    be finite, refused before a simulator sees them (MuJoCo would write MUJOCO_LOG.TXT into the working
    folder) as a DataError, which the CLI reports as one line."""
    moving = ~done if active is None else ~done & np.asarray(active, dtype=bool)
    rows = np.flatnonzero(moving)
    if not np.isfinite(commands[rows]).all():
        raise DataError(f"non-finite {what} (nan or inf) reached the environment: the policy's actions are not "
                        "finite")
    return rows


class Simulator(Protocol):
    """A batch of episodes advanced together; finished episodes stay frozen.

    A state (what `snapshot` returns and `restore` takes) holds everything needed to continue its rows
    bit for bit and offers `take(indices)` (a copy of some rows, in order, repeats allowed) and
    `concatenate(states)` (a class or static method), so a protocol can copy a matched state into branches;
    a dataclass of batch arrays gets both by subclassing `BatchState`.
    """

    POSITION: slice  # the part of an observation frame that trails, paths and separations measure

    def initial_state(self, episodes: np.ndarray) -> Any:
        """The reset state of stream episodes `episodes` (episode e resets alike whatever else runs)."""

    def snapshot(self) -> Any: ...

    def restore(self, state: Any) -> None: ...

    def observation(self) -> np.ndarray:
        """(n, obs_dim) the current observation frame of every row."""

    def live(self) -> np.ndarray:
        """(n,) rows still running."""

    def steps(self) -> np.ndarray:
        """(n,) env steps each row has taken."""

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """One env step of every live row whose `active` is true (the others neither move nor count a step)."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class Evaluation:
    """Where a checkpoint is evaluated: how to build the simulator, and what its tables record of it.

    `columns` are identity columns the per-episode tables carry after method, seed and eval seed;
    `protocol_columns` those of intervention and control tables (after method and seed); `meta` goes
    into every table's metadata; `tag` is appended to the tables' names (another backend, another
    first reset seed)."""

    make: Callable[[], Simulator]
    columns: dict[str, Any] = field(default_factory=dict)
    protocol_columns: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    tag: str = ""
    horizon: int = 0  # env steps after which an episode ends at the latest
    release: Callable[[], None] = lambda: None  # frees what `make` shares (a physics model)

    def __enter__(self) -> Evaluation:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


@dataclass(frozen=True)
class Replay:
    """What `slfm replay` writes: per env step and per sequence (`name` names each), the metadata both tables
    carry, and the file tag naming the sequences and the setting they ran in."""

    steps: Any  # pandas DataFrame
    episodes: Any
    meta: dict[str, Any]
    tag: str
    summary: str  # one line for the terminal


@dataclass(frozen=True)
class DecisionRule:
    """Where the same-prefix protocol takes a matched state: at the first policy call of a free episode at
    which `at(state, rows)` holds (evaluated just before the call, on the rollout state: observation
    history, simulator state, call counters). `possible(state)` (after a call; None: until the episode
    ends) says which rows may still meet the rule later, so the search drops the others."""

    label: str  # the tables' decision_rule, e.g. "band", "depth>=-0.15", "near<=60px"
    depth: float  # the tables' decision_depth (NaN where the rule has none)
    at: Callable[[Any], np.ndarray]
    possible: Callable[[Any], np.ndarray] | None = None


@dataclass(frozen=True)
class ProtocolSetting:
    """A task's same-prefix protocol setting under the options a command gave."""

    rules: tuple[DecisionRule, ...]
    options: dict[str, Any]  # what the table's metadata records of the task's own options
    tag: str = ""  # appended to the intervention table's name (one table per rule family)
    entropy_threshold: float = 0.0  # default fraction of ln K the decision call's pi(.|s) entropy must reach
    n_states: int = 64  # default matched states per rule
    candidates_per_state: int = 4  # default free episodes searched per matched state
    chunk: int = 40  # default matched states per resumable part
    hint: str = "raise --candidates"  # what to do when no state is found


class Task:
    """The base of every task; see the module docstring. Subclasses set the class attributes and implement
    `dataset`; a simulated task also implements the evaluation methods."""

    name: str = ""
    label: str | None = None  # the report's name; None: `name`
    obs_dim: int = 0
    act_dim: int = 0
    simulated: bool = True  # False: the harness samples actions for states (the crossing diagnostic)
    outcome_name: str = "outcome"
    outcome_labels: tuple[str, ...] | None = None
    metrics: tuple[str, ...] = ()  # per-episode columns the report averages (beside success)
    # The dtypes of the task's own columns the report reads (slfm_cli.core.tables: STR, INT, BOOL, FLOAT, ANY),
    # beside the ones every task's tables have: per episode, per step, per intervention pair; a sampling task
    # declares the schema of each table `sample` writes.
    episode_schema: dict[str, str] = {}
    step_schema: dict[str, str] = {}
    pair_schema: dict[str, str] = {}
    sample_schemas: dict[str, Any] = {}
    default_episodes: int = 50  # rollouts of a deployment unless a command asks for others
    horizon: int = 1000  # env steps after which an episode ends at the latest (Evaluation.horizon may be shorter)

    # -- training --------------------------------------------------------------------------------
    def defaults(self) -> dict[str, Any]:
        """Config overrides (same nesting as RunConfig) this task trains with by default."""
        return {}

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        """cfg with whatever the task decides when a run starts (e.g. the simulator backend)."""
        return cfg

    def configure(self, cfg: RunConfig) -> Task:
        """This task for a run config: a task whose sizes or environment come from the config (the generic
        gymnasium task's [gym] section) binds them here, before its sizes are read; default: itself."""
        return self

    def smallest_evaluation(self) -> dict[str, Any]:
        """Evaluation options of the contract test's rollouts (a shorter horizon where episodes are long)."""
        return {}

    def smallest_run(self, folder: Path) -> dict[str, Any]:
        """Config overrides of the smallest run that exercises this task without data files (tiny networks, a
        few demonstrations the task makes itself, written under `folder` if it needs files): what the task
        contract test (tests/test_task_contract.py) trains."""
        return {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
                "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1}}

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        """Training pairs built with cfg.data's history and chunking (un-normalised)."""
        raise NotImplementedError

    # -- evaluation ------------------------------------------------------------------------------
    def evaluation(self, cfg: RunConfig, options: dict[str, Any], data_root: Path | None) -> Evaluation:
        """Where a checkpoint trained with cfg is evaluated under the given evaluation options."""
        raise ConfigError(f"task '{self.name}' has no simulator: it is evaluated by sampling actions only")

    def trained_setting(self, cfg: RunConfig) -> dict[str, Any]:
        """Identity columns of tables made from a checkpoint outside an evaluation (source separation on the
        training states): the setting it was trained for, as the evaluation's columns name it."""
        return {}

    def stored_evaluation(self, meta: dict[str, Any], rows) -> dict[str, Any]:
        """The evaluation options that rebuild the setting a stored table of this task was made in (its metadata
        and its rows' identity columns), to re-simulate what it holds."""
        return {}

    def outcomes(self, state) -> list[str]:
        """The outcome label of every row of a final simulator state."""
        raise NotImplementedError

    def success(self, state) -> np.ndarray:
        """(n,) bool: whether each row of a final simulator state succeeded."""
        raise NotImplementedError

    def episode_steps(self, state) -> np.ndarray:
        """(n,) env steps of each row of a simulator state."""
        return np.asarray(state.steps)

    def episode_columns(self, state, episodes: np.ndarray, evaluation: Evaluation) -> dict[str, Any]:
        """The per-episode table's task columns, in order (after method, seed, eval seed, the evaluation's
        identity columns and `episode`; before `n_calls` and `handles`)."""
        return {"success": self.success(state), "steps": self.episode_steps(state),
                self.outcome_name: self.outcomes(state)}

    def step_columns(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        """The per-step table's columns from observation frames (n, obs_dim): default every entry."""
        return {f"obs_{i}": frames[:, i] for i in range(frames.shape[1])}

    def protocol(self, options: dict[str, Any]) -> ProtocolSetting:
        """The same-prefix protocol's rules under the task options a command gave (refuse unknown ones)."""
        unknown = sorted(k for k, v in options.items() if v is not None)
        if unknown:
            raise ConfigError(f"task '{self.name}' takes none of the protocol options {', '.join(unknown)}")
        return ProtocolSetting(rules=(DecisionRule("first-call", math.nan, lambda s: np.ones(len(s.calls), bool)),),
                               options={})

    def state_key(self, prefix, row: int) -> bytes:
        """The bytes that name a decision state's physical state (its observation history, by default)."""
        return np.ascontiguousarray(prefix.history[row]).tobytes()

    def pair_row(self, pair: PairContext) -> dict[str, Any]:
        """One row of the intervention table: a pair of branches of a matched state (see PairContext). The default
        layout: the state's columns, the intervention, then both branches' outcome, success and steps, their
        separation, the gap between their first action chunks and, for the exact controls of the first states,
        branch a's positions."""
        return {**pair.state_columns(), f"{self.outcome_name}_at_decision": pair.outcome_at_decision,
                **pair.intervention_columns(),
                f"{self.outcome_name}_a": pair.outcome_a, f"{self.outcome_name}_b": pair.outcome_b,
                "success_a": pair.success_a, "success_b": pair.success_b, "steps_a": pair.steps_a,
                "steps_b": pair.steps_b, "future_sep": pair.separation(), "first_chunk_gap": pair.chunk_gap,
                "path": pair.path_a() if pair.keep_path else None}

    def sample(self, ck, seed: int, n_samples: int, n_paths: int) -> dict[str, Any]:
        """A sampling task's deployment (`simulated` false): {table name suffix: DataFrame}, written as
        `NAME_SUFFIX-TAG.parquet` of kind `NAME_SUFFIX`."""
        raise NotImplementedError

    # -- open-loop replay (`slfm replay`) -----------------------------------------------------------
    def replay(self, sequences: Path | None, options: dict[str, Any],
               data_root: Path | None) -> Callable[[], Replay]:
        """Recorded command sequences run open-loop from reset through the task's simulator, to check it
        against the one the demonstrations were recorded on: the demonstrations' own (`sequences` None) or a
        user's table. Checks its inputs and builds the simulator, then returns the run itself, which the
        command calls once its output folder is known to be usable (bad input makes no folder). Default:
        refused, for a task whose demonstrations do not start from states its simulator resets to (a replay
        from another start checks nothing)."""
        raise ConfigError(f"task '{self.name}' has no open-loop replay: its demonstrations do not start from "
                          "states its simulator resets to")

    # -- reporting ------------------------------------------------------------------------------
    def report(self, tables: dict[str, Any], out: Path) -> tuple[list[str], dict[str, Any]] | None:
        """The report's sections on this task's tables (all tables by kind; figures go to `out`) and what they
        derive for the scorecard; None (the default): slfm's sections of the task (the paper's for its built-in
        tasks; for any other, success, outcome entropy and metrics per method and what the interventions
        changed). Route control is reported for every task alike, after every task's sections."""
        return None

    # -- rendering ------------------------------------------------------------------------------
    # A video draws, at every env step, one `drawable` per episode (what the task's scene pictures of a state)
    # and a trail of points; the defaults draw the observation's POSITION part on a plain canvas.
    pair_outcome_prefix: str | None = None  # the intervention table's outcome columns PREFIX_a / _b (outcome_name)
    pair_path_column: str = "path"  # the intervention table's stored branch path (POSITION part per step)
    position_bounds: tuple[tuple[float, float], tuple[float, float]] = ((-1.0, 1.0), (-1.0, 1.0))

    def drawables(self, sim: Simulator) -> list:
        """Per row of the simulator's current state, what the scene draws of it."""
        return list(sim.observation()[:, sim.POSITION].copy())

    def trail(self, sim: Simulator, drawables: np.ndarray) -> np.ndarray:
        """(n, 2) the trail point of each drawable (default: the drawable is the position)."""
        return np.asarray(drawables, dtype=np.float64)[:, :2]

    def describe(self, state, row: int) -> str:
        """A branch's or episode's outcome in a caption: 'route 012 | success'."""
        done = "success" if bool(self.success(state)[row]) else "no success"
        return f"{self.outcome_name} {self.outcomes(state)[row]} | {done}"

    def replay_episode(self, sim: Simulator, steps, episode_row) -> tuple[list, np.ndarray, str]:
        """A stored free episode as (drawables after reset and after every step, their trail points, caption),
        from its per-step table (ReproductionError where the table cannot be the episode it names). Default: the
        reset from the simulator, then the stored positions."""
        ep = _stored_steps(steps, episode_row)
        sim.restore(sim.initial_state(np.array([int(episode_row.episode)])))
        start = self.drawables(sim)[0]
        columns = [c for c in ep.columns if c.startswith("obs_")]
        frames = ep[columns].to_numpy(np.float64)
        states = [start] + list(frames[:, sim.POSITION])
        return states, self.trail(sim, np.asarray(states)), f"episode {episode_row.episode} | {self.outcome_name} " \
            f"{getattr(episode_row, self.outcome_name, '?')}"

    def scene(self, sim: Simulator, width: int, height: int, camera: str, links: bool | None = None):
        """(draw(drawable, trail_xy, trail_colours) -> RGB frame (H, W, 3) uint8, close) of this task's pictures;
        None (the default): the trail of positions within `position_bounds` on a plain canvas."""
        return None


@dataclass
class PairContext:
    """One pair of branches of a matched state, as a task's `pair_row` reads it."""

    state: Any  # the matched state's row: state_id, decision_rule, decision_depth, episode, decision_call, ...
    decision_state: str  # a digest of the state's physical state (Task.state_key)
    entropy_threshold: float  # the decision rule's entropy threshold as applied (0 for a method without handles)
    min_prefix_calls: int
    outcome_at_decision: str  # the outcome label of the prefix's state (what was decided before the branches)
    kind: str  # the intervention
    handle_a: int
    handle_b: int
    row_a: int
    row_b: int
    final: Any  # the branches' final simulator state
    outcomes: Sequence[str]
    successes: np.ndarray
    steps: np.ndarray
    frames: list[np.ndarray]  # per branch row, its observation after every step from the decision on
    chunks: np.ndarray  # (rows, chunk * act_dim) the action chunk each branch made at its decision call
    keep_path: bool  # the row stores branch a's path (an exact control of the first states of a rule)
    position: slice
    evaluation: Evaluation

    def state_columns(self) -> dict[str, Any]:
        s = self.state
        return {"state_id": s.state_id, "decision_rule": s.decision_rule, "decision_depth": s.decision_depth,
                "episode": s.episode, "decision_call": s.decision_call, "decision_step": s.decision_step,
                "decision_entropy": s.decision_entropy, "decision_state": self.decision_state,
                "entropy_threshold": self.entropy_threshold, "min_prefix_calls": self.min_prefix_calls}

    def intervention_columns(self) -> dict[str, Any]:
        return {"intervention": self.kind, "handle_a": self.handle_a, "handle_b": self.handle_b}

    @property
    def outcome_a(self) -> str:
        return self.outcomes[self.row_a]

    @property
    def outcome_b(self) -> str:
        return self.outcomes[self.row_b]

    @property
    def success_a(self) -> bool:
        return bool(self.successes[self.row_a])

    @property
    def success_b(self) -> bool:
        return bool(self.successes[self.row_b])

    @property
    def steps_a(self) -> int:
        return int(self.steps[self.row_a])

    @property
    def steps_b(self) -> int:
        return int(self.steps[self.row_b])

    @property
    def chunk_gap(self) -> float:
        return float(np.linalg.norm(self.chunks[self.row_a] - self.chunks[self.row_b]))

    def positions(self, row: int) -> np.ndarray:
        frames = self.frames[row]
        return frames[:, self.position] if len(frames) else np.zeros((0, 2))

    def separation(self, a: np.ndarray | None = None, b: np.ndarray | None = None) -> float:
        """Mean distance between the two branches' trajectories (positions by default) over the steps after the
        decision, up to the later branch's end, a finished branch holding its final point."""
        a = self.positions(self.row_a) if a is None else a
        b = self.positions(self.row_b) if b is None else b
        n = max(len(a), len(b))
        if n == 0:
            return 0.0
        pad = lambda p: np.concatenate([p, np.repeat(p[-1:], n - len(p), 0)]) if len(p) < n else p  # noqa: E731
        return float(np.linalg.norm(pad(a) - pad(b), axis=1).mean())

    def path_a(self) -> list[float]:
        return self.positions(self.row_a).astype(np.float32).reshape(-1).tolist()


class ReproductionError(ValueError):
    """The stored rows and their replay disagree: a video would show another episode."""


def _stored_steps(steps, episode_row):
    """An episode's rows of a per-step table in step order, checked to hold steps 1..T."""
    ep = steps.sort_values("step", kind="stable")
    if len(ep) == 0:
        raise ReproductionError(f"the steps table has no rows of episode {episode_row.episode}")
    if not np.array_equal(ep.step.to_numpy(), np.arange(1, len(ep) + 1)):
        raise ReproductionError(f"episode {episode_row.episode}: the steps table's steps are not 1..{len(ep)}")
    return ep


def refuse_options(task: str, given: dict[str, Any], takes: Sequence[str]) -> None:
    """A ConfigError naming the evaluation or protocol options (as CLI options) a task does not take."""
    names = {v: k for k, v in {**EVALUATION_OPTIONS, **PROTOCOL_OPTIONS}.items()}
    extra = [names.get(k, k) for k, v in given.items() if v not in (None, False) and k not in takes]
    if extra:
        raise ConfigError(f"{', '.join(extra)}: not options of task '{task}'")
