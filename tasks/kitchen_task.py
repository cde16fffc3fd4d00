"""D4RL Kitchen as a task of the harness (`--task kitchen`): demonstrations, evaluation, outcome label, decision
rules. The simulator and the protocol's numbers are tasks/kitchen.py's; the data tasks/kitchen_data.py's.

Training defaults follow Diffusion Policy's low-dim Kitchen setting (2 observation frames, 16-step action
chunks of which 8 run open-loop) with the paper's K = 8 handles. data.variant names the D4RL dataset
(default `partial`: its demonstrations include runs through all four targets, so success is learnable;
`mixed` has none, `complete` 19 runs of one order); data.source = scripted trains on the scripted
demonstrator instead (no dataset needed).

Same-prefix protocol: rule `after-k` (k from --depths, default 0 and 1) takes the matched state at the
first policy call after the episode's k-th completed subtask (k = 0: its first call). The prefix has then
fixed the first k entries of the outcome label, so a branch pair whose orders differ shows the handle
choosing which subtask comes next (or later) from the same physical state, the Kitchen form of the route
decision; `next_a` / `next_b` name the first subtask each branch completed after the decision. Rows that
have passed k subtasks can no longer meet the rule and are dropped from the search.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset, episodes_to_dataset
from slfm_cli.core.tables import INT, STR
from slfm_cli.core.task_contract import DecisionRule, Evaluation, PairContext, ProtocolSetting, Task, refuse_options
from tasks.kitchen import (
    ACT_DIM,
    ENV_ID,
    MAX_STEPS,
    NO_SUBTASK,
    NOT_DONE,
    OBS_DIM,
    SUBTASKS,
    KitchenSimulator,
    simulator_version,
    subtask_column,
)

DATA_SOURCES = ("real", "scripted")
DEFAULT_DEPTHS = (0, 1)
# Names of the 59 observation entries (the env's layout): robot joint positions and velocities, then the
# kitchen objects' joint positions (21: the kettle's free joint is 7) and velocities (20)
STEP_COLUMNS = ([f"robot_q{i}" for i in range(9)] + [f"robot_dq{i}" for i in range(9)]
                + [f"object_q{i}" for i in range(21)] + [f"object_dq{i}" for i in range(20)])


def next_subtask(completed_step: np.ndarray, after_step: int) -> str:
    """The first subtask a row (7 completion steps) completed after env step `after_step` (ties: SUBTASKS order)."""
    later = [(int(s), i) for i, s in enumerate(completed_step) if s != NOT_DONE and s > after_step]
    return SUBTASKS[min(later)[1]] if later else NO_SUBTASK


class KitchenTask(Task):
    name = "kitchen"
    label = "D4RL Kitchen"
    obs_dim = OBS_DIM
    act_dim = ACT_DIM
    outcome_name = "order"
    outcome_labels = None  # orders of up to seven subtasks: not a small finite set
    metrics = ("completed", "four_target")
    default_episodes = 24  # the paper's eight environments at seed offsets 0, 8 and 16 (reset seeds 0..23)
    horizon = MAX_STEPS
    episode_schema = {"reset_seed": INT, "order": STR, "completed": INT, "four_target": INT,
                      **{subtask_column(t): INT for t in SUBTASKS}}
    pair_schema = {"next_a": STR, "next_b": STR, "completed_a": INT, "completed_b": INT,
                   "four_target_a": INT, "four_target_b": INT}
    # the arm's first two joint angles (rad, within the Panda's limits): where a plain canvas draws POSITION
    position_bounds = ((-2.9, 2.9), (-1.8, 1.8))

    # -- training --------------------------------------------------------------------------------
    def defaults(self) -> dict[str, Any]:
        return {"model": {"n_handles": 8},
                "data": {"obs_history": 2, "action_chunk": 16, "execute_steps": 8, "variant": "partial",
                         "resimulate": False, "n_demos": 24}}

    def smallest_run(self, folder: Path) -> dict[str, Any]:
        """Two scripted demonstrations (no dataset)."""
        return {**super().smallest_run(folder), "data": {"source": "scripted", "n_demos": 2}}

    def smallest_evaluation(self) -> dict[str, Any]:
        return {"max_steps": 24}  # three policy calls: the decision call and a window of two

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        from tasks.kitchen_data import dataset_id

        if cfg.env.backend != "auto":
            raise ConfigError(f"Kitchen runs on {ENV_ID} only (env.backend = '{cfg.env.backend}'; leave it 'auto')")
        if cfg.data.source not in DATA_SOURCES:
            raise ConfigError(f"unknown kitchen data source '{cfg.data.source}' ({' | '.join(DATA_SOURCES)})")
        if cfg.data.source == "real":
            dataset_id(cfg.data.variant)
        return cfg

    def episodes(self, cfg: RunConfig, data_root: Path | None):
        from tasks.kitchen_data import load_kitchen_demos, scripted_kitchen_demos

        self.resolve(cfg, data_root)
        if cfg.data.source == "scripted":
            return scripted_kitchen_demos(cfg.data.n_demos, cfg.seed)
        return load_kitchen_demos(cfg.data.variant, data_root)

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        # actions are joint velocities: a chunk running past the end holds still (zero padding)
        return episodes_to_dataset(self.episodes(cfg, data_root), cfg.data.obs_history, cfg.data.action_chunk)

    # -- evaluation ------------------------------------------------------------------------------
    def evaluation(self, cfg: RunConfig, options: dict[str, Any], data_root: Path | None) -> Evaluation:
        from slfm_cli.core.config import check_seed

        refuse_options(self.name, options, ("first_seed", "max_steps"))
        first_seed = 0 if options.get("first_seed") is None else check_seed(options["first_seed"], "--first-seed")
        max_steps = int(options.get("max_steps") or MAX_STEPS)  # shorter episodes: a test's
        simulators: list[KitchenSimulator] = []

        def make() -> KitchenSimulator:
            simulators.append(KitchenSimulator(first_seed=first_seed, max_steps=max_steps))
            return simulators[-1]

        def release() -> None:
            while simulators:
                simulators.pop().close()

        return Evaluation(make=make, columns={"backend": ENV_ID}, protocol_columns={"backend": ENV_ID},
                          meta={"simulator": simulator_version(), "first_seed": first_seed, "max_steps": max_steps},
                          tag="" if first_seed == 0 else f"-t{first_seed}", horizon=max_steps, release=release)

    def stored_evaluation(self, meta: dict[str, Any], rows) -> dict[str, Any]:
        first_seed = meta.get("first_seed", (meta.get("intervene") or meta.get("control") or {}).get("first_seed"))
        return {} if first_seed is None else {"first_seed": int(first_seed)}

    def outcomes(self, state) -> list[str]:
        return state.orders()

    def success(self, state) -> np.ndarray:
        return state.success

    def episode_columns(self, state, episodes: np.ndarray, evaluation: Evaluation) -> dict[str, Any]:
        return {"reset_seed": state.reset_seed, "success": state.success, "steps": state.steps,
                self.outcome_name: state.orders(), "completed": state.completed, "four_target": state.four_target,
                **{subtask_column(t): state.completed_step[:, i] for i, t in enumerate(SUBTASKS)}}

    def step_columns(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        return {name: frames[:, i] for i, name in enumerate(STEP_COLUMNS)}

    def protocol(self, options: dict[str, Any]) -> ProtocolSetting:
        refuse_options(self.name, options, ("depths",))
        depths = options.get("depths")
        if isinstance(depths, str):  # `--depths 0,1` as the command gives it
            try:
                depths = tuple(float(k) for k in depths.split(",") if k.strip())
            except ValueError:
                raise ConfigError(f"Kitchen's --depths are comma-separated integers, got '{depths}'") from None
        depths = DEFAULT_DEPTHS if depths is None else tuple(depths)

        def whole(k) -> bool:
            return isinstance(k, int | float) and not isinstance(k, bool) and math.isfinite(k) and k == int(k)

        if not depths or not all(whole(k) and 0 <= k < len(SUBTASKS) for k in depths):
            raise ConfigError(f"Kitchen's --depths are numbers of completed subtasks, integers in [0, "
                              f"{len(SUBTASKS) - 1}], got {', '.join(map(str, depths)) or 'none'}")
        depths = tuple(dict.fromkeys(int(k) for k in depths))
        return ProtocolSetting(
            rules=tuple(self.rule(k) for k in depths), options={"depths": list(depths)},
            n_states=16, candidates_per_state=2, chunk=8,
            hint="raise --candidates, or take smaller --depths (fewer free episodes complete k subtasks)")

    @staticmethod
    def rule(k: int) -> DecisionRule:
        """after-k: the first policy call after the k-th completed subtask."""
        return DecisionRule(label=f"after-{k}", depth=float(k), at=lambda s: s.env.completed == k,
                            possible=lambda s: s.env.completed < k)

    def pair_row(self, pair: PairContext) -> dict[str, Any]:
        final, step = pair.final, int(pair.state.decision_step)
        return {**super().pair_row(pair),
                "completed_a": int(final.completed[pair.row_a]), "completed_b": int(final.completed[pair.row_b]),
                "four_target_a": int(final.four_target[pair.row_a]),
                "four_target_b": int(final.four_target[pair.row_b]),
                "next_a": next_subtask(final.completed_step[pair.row_a], step),
                "next_b": next_subtask(final.completed_step[pair.row_b], step)}
