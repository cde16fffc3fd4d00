"""PushT through the task contract (slfm_cli/core/task_contract.py): Diffusion Policy's demonstrations, the
gym-pusht simulation (tasks/pusht.py), the side of the T the agent touches first as the outcome.

Decision rule (`--near`, default 60 px): the first policy call at which the agent is within `near` px of the
T's outline and has not yet touched it, so every branch's first contact is decided after the prefix."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset, Episode, episodes_to_dataset
from slfm_cli.core.tables import ANY, BOOL, FLOAT, INT, STR
from slfm_cli.core.task_contract import DecisionRule, Evaluation, PairContext, ProtocolSetting, Task, refuse_options

BACKEND = "gym-pusht"
DEFAULT_NEAR = 60.0


class PushTTask(Task):
    name = "pusht"
    label = "PushT"
    obs_dim = 20  # 9 block keypoints, agent x, y
    act_dim = 2  # absolute agent target
    outcome_name = "first_contact_side"
    outcome_labels = ("cap", "right", "foot", "left", "none")
    metrics = ("max_coverage", "final_coverage")
    horizon = 300  # tasks.pusht.MAX_STEPS
    episode_schema = {"reset_seed": INT, "max_coverage": FLOAT}
    pair_schema = {"decision_rule": STR, "decision_step": INT, "decision_state": STR, "strategy_changed": BOOL,
                   "future_sep_px": FLOAT, "block_sep_px": FLOAT, "agent_path": ANY, "block_path": ANY}

    def defaults(self) -> dict[str, Any]:
        # Diffusion Policy's low-dim PushT setting: 2 observation frames, a 16-step action chunk
        # of which 8 are executed open-loop before the next policy call
        return {"data": {"obs_history": 2, "action_chunk": 16, "execute_steps": 8, "resimulate": False,
                         "n_demos": 16},
                "env": {"backend": BACKEND}}

    def smallest_evaluation(self) -> dict[str, Any]:
        return {"max_steps": 60}

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        if cfg.env.backend not in (BACKEND, "auto"):
            raise ConfigError(f"PushT runs on the {BACKEND} simulator only (env.backend = '{cfg.env.backend}')")
        if cfg.data.source not in ("real", "scripted"):
            raise ConfigError(f"unknown pusht data source '{cfg.data.source}' (real | scripted)")
        return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, backend=BACKEND))

    def demos(self, cfg: RunConfig, data_root: Path | None):
        from tasks.pusht_data import load_pusht_demos, pusht_store, scripted_pusht_demos

        if cfg.data.source == "scripted":
            return scripted_pusht_demos(cfg.data.n_demos, cfg.seed)
        return load_pusht_demos(pusht_store(data_root))

    def smallest_run(self, folder: Path) -> dict[str, Any]:
        """The built-in data's smallest run (no files)."""
        return {**super().smallest_run(folder), "data": {"source": "scripted", "n_demos": 3}}

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        episodes = [Episode(obs=d.obs, actions=d.actions) for d in self.demos(cfg, data_root)]
        return episodes_to_dataset(episodes, cfg.data.obs_history, cfg.data.action_chunk, pad="edge")

    # -- evaluation ------------------------------------------------------------------------------
    def evaluation(self, cfg: RunConfig, options: dict[str, Any], data_root: Path | None) -> Evaluation:
        """gym-pusht; test episode e resets with seed `first_seed` + e (Diffusion Policy's test seeds from
        100000)."""
        from slfm_cli.core.config import check_seed
        from tasks.pusht import MAX_STEPS, TEST_SEED, PushTEnv, simulator_version

        if options.get("backend") not in (None, BACKEND):
            raise ConfigError(f"PushT runs on {BACKEND} only, not --backend {options['backend']}")
        refuse_options(self.name, {k: v for k, v in options.items() if k != "backend"}, ("first_seed", "max_steps"))
        first_seed = TEST_SEED if options.get("first_seed") is None else check_seed(options["first_seed"],
                                                                                   "--first-seed")
        max_steps = int(options.get("max_steps") or MAX_STEPS)  # shorter episodes: a test's or a benchmark's
        version = simulator_version()
        return Evaluation(make=lambda: PushTEnv(first_seed=first_seed, max_steps=max_steps),
                          columns={"backend": BACKEND}, protocol_columns={"backend": BACKEND, "simulator": version},
                          meta={"backend": BACKEND, "simulator": version, "first_seed": first_seed},
                          tag="" if first_seed == TEST_SEED else f"-t{first_seed}", horizon=max_steps)

    def stored_evaluation(self, meta: dict[str, Any], rows) -> dict[str, Any]:
        first_seed = meta.get("first_seed", (meta.get("intervene") or meta.get("control") or {}).get("first_seed"))
        return {} if first_seed is None else {"first_seed": int(first_seed)}

    def outcomes(self, state) -> list[str]:
        from tasks.pusht import side_name

        return [side_name(s) for s in state.first_contact_side]

    def success(self, state) -> np.ndarray:
        return state.success.copy()

    def episode_columns(self, state, episodes: np.ndarray, evaluation: Evaluation) -> dict[str, Any]:
        from tasks.pusht import main_side, side_name

        return {"reset_seed": state.reset_seed.copy(), "max_coverage": state.score.copy(),
                "final_coverage": state.coverage.copy(), "success": state.success.copy(), "steps": state.steps.copy(),
                "first_contact_side": self.outcomes(state), "first_contact_step": state.first_contact_step.copy(),
                "main_contact_side": [side_name(s) for s in main_side(state.contact_steps)]}

    def step_columns(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        from tasks.pusht import block_pose

        pose = block_pose(frames)
        return {"agent_x": frames[:, 18], "agent_y": frames[:, 19], "block_x": pose[:, 0], "block_y": pose[:, 1],
                "block_angle": pose[:, 2]}

    def protocol(self, options: dict[str, Any]) -> ProtocolSetting:
        refuse_options(self.name, options, ("near",))
        near = DEFAULT_NEAR if options.get("near") is None else float(options["near"])
        if not (math.isfinite(near) and 15.0 < near <= 512.0):
            raise ConfigError(f"--near must lie in (15, 512] px (the agent's radius is 15), got {near:g}")
        rule = DecisionRule(f"near<={near:g}px", near, _near(near), _untouched)
        return ProtocolSetting(rules=(rule,), options={"near": near}, n_states=50, candidates_per_state=2, chunk=10,
                               hint="raise --near or --candidates")

    def state_key(self, prefix, row: int) -> bytes:
        return (np.ascontiguousarray(prefix.history[row]).tobytes()
                + np.ascontiguousarray(prefix.env.block[row]).tobytes())

    def pair_row(self, pair: PairContext) -> dict[str, Any]:
        from tasks.pusht import POSITION, block_pose, main_side, side_name

        st, fe, ra, rb = pair.state, pair.final, pair.row_a, pair.row_b
        main = main_side(fe.contact_steps[[ra, rb]])
        agent = [pair.frames[r][:, POSITION] if len(pair.frames[r]) else np.zeros((0, 2)) for r in (ra, rb)]
        block = [block_pose(pair.frames[r]) if len(pair.frames[r]) else np.zeros((0, 3)) for r in (ra, rb)]
        keep = pair.keep_path
        return {"state_id": st.state_id, "decision_rule": st.decision_rule, "decision_depth": st.decision_depth,
                "episode": st.episode, "reset_seed": int(pair.evaluation.meta["first_seed"]) + int(st.episode),
                "decision_call": st.decision_call, "decision_step": st.decision_step,
                "decision_state": pair.decision_state, **pair.intervention_columns(),
                "side_a": pair.outcome_a, "side_b": pair.outcome_b,
                "strategy_changed": pair.outcome_a != pair.outcome_b,
                "main_side_a": side_name(main[0]), "main_side_b": side_name(main[1]),
                "main_side_changed": bool(main[0] != main[1]),
                "contact_step_a": int(fe.first_contact_step[ra]), "contact_step_b": int(fe.first_contact_step[rb]),
                "coverage_a": float(fe.score[ra]), "coverage_b": float(fe.score[rb]),
                "success_a": pair.success_a, "success_b": pair.success_b, "steps_a": pair.steps_a,
                "steps_b": pair.steps_b, "future_sep_px": pair.separation(agent[0], agent[1]),
                "block_sep_px": pair.separation(block[0][:, :2], block[1][:, :2]),
                "first_chunk_gap_px": pair.chunk_gap,
                "agent_path": agent[0].astype(np.float32).reshape(-1).tolist() if keep else None,
                "block_path": block[0].astype(np.float32).reshape(-1).tolist() if keep else None}


    # -- rendering ------------------------------------------------------------------------------
    pair_outcome_prefix = "side"
    pair_path_column = "agent_path"

    def drawables(self, sim) -> list:
        """The pose gym-pusht draws: agent x, y, block x, y, angle."""
        state = sim.state()
        return list(np.concatenate([state.agent, state.block], axis=1).copy())

    def describe(self, state, row: int) -> str:
        outcome = "success" if state.success[row] else f"coverage {float(state.score[row]):.2f}"
        return f"first contact {self.outcomes(state)[row]} | {outcome}"

    def replay_episode(self, sim, steps, episode_row) -> tuple[list, np.ndarray, str]:
        """The reset pose (gym-pusht's reset with the episode's seed), then the stored poses after every step."""
        from slfm_cli.core.task_contract import _stored_steps

        ep = _stored_steps(steps, episode_row)
        reset = sim.initial_state(np.array([int(episode_row.episode)]))
        start = np.r_[reset.agent[0], reset.block[0]]
        poses = np.vstack([start, ep[["agent_x", "agent_y", "block_x", "block_y", "block_angle"]].to_numpy(np.float64)])
        outcome = "success" if episode_row.success else f"max coverage {episode_row.max_coverage:.2f}"
        return list(poses), poses[:, :2], (f"episode {episode_row.episode} (reset seed {int(reset.reset_seed[0])}) | "
                                           f"first contact {episode_row.first_contact_side} | {outcome}")

    def scene(self, sim, width: int, height: int, camera: str, links: bool | None = None):
        from tasks import scenes

        scene = scenes.PushTScene(width, height)
        return (lambda s, xy, c: scene.frame(s[:2], s[2:], xy, c)), scene.close


def _gap(env_state) -> np.ndarray:
    """(n,) distance from each agent's centre to its T's outline."""
    from tasks.pusht import outline_distance, to_block_frame

    local = to_block_frame(env_state.agent, env_state.block[:, :2], env_state.block[:, 2])
    return outline_distance(local)[0]


def _near(near: float):
    from tasks.pusht import NO_CONTACT

    return lambda state: (state.env.first_contact_side == NO_CONTACT) & (_gap(state.env) <= near)


def _untouched(state) -> np.ndarray:
    from tasks.pusht import NO_CONTACT

    return state.env.first_contact_side == NO_CONTACT
