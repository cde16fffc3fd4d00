"""Forks as an slfm task: the generic gymnasium task (tasks/gym_task.py) fixed to this package's env, dataset and
labeller, with its own decision rule and per-step columns."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from slfm_cli.core.config import ConfigError
from slfm_cli.core.task_contract import DecisionRule, ProtocolSetting, refuse_options
from tasks.gym_task import GymSpec, GymTask, Trajectory

from .demos import dataset_folder
from .env import GAPS, MAX_STEPS, WALL_Y_HIGH, WALL_Y_LOW

NO_FORK = "none"
DEFAULT_NEAR = 0.25  # over a policy call's travel (4 steps of at most 0.06): every crossing has a call in the band


def fork_label(trajectory: Trajectory) -> str:
    """The gap an episode crossed the wall through ('none' while it has not crossed)."""
    y = trajectory.observations[:, 1]
    beyond = np.flatnonzero(y > WALL_Y_HIGH)
    if not len(beyond):
        return NO_FORK
    x = trajectory.observations[beyond[0], 0]
    return min(GAPS, key=lambda name: abs(GAPS[name] - x))


class ForksTask(GymTask):
    name = "forks"
    label = "Forks (example plugin)"
    outcome_name = "fork"
    outcome_labels = (*GAPS, NO_FORK)
    metrics = ("return",)
    spec = GymSpec(env_id="slfm_forks:Forks-v0", dataset=str(dataset_folder()), labeller="slfm_forks:fork_label",
                   format="lerobot", max_steps=MAX_STEPS)
    position = slice(0, 2)
    position_bounds = ((-1.0, 1.0), (0.0, 1.2))  # the arena
    default_episodes = 30
    horizon = MAX_STEPS

    def defaults(self) -> dict[str, Any]:
        # two frames tell the agent its velocity's direction; 8-step chunks, 4 executed per call
        return {"data": {"obs_history": 2, "action_chunk": 8, "execute_steps": 4, "resimulate": False},
                "model": {"n_handles": 3}}

    def step_columns(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        return {"x": frames[:, 0], "y": frames[:, 1], "vx": frames[:, 2], "vy": frames[:, 3]}

    def protocol(self, options: dict[str, Any]) -> ProtocolSetting:
        """before-fork: the first policy call within `near` below the wall, before the agent has met it (the
        fork is still open: each gap is as reachable as the others)."""
        refuse_options(self.name, options, ("near",))
        near = DEFAULT_NEAR if options.get("near") is None else float(options["near"])
        if not (math.isfinite(near) and 0 < near <= WALL_Y_LOW):
            raise ConfigError(f"--near must lie in (0, {WALL_Y_LOW}] (distance below the wall), got {near}")

        def y(s) -> np.ndarray:
            return s.history[:, -1, 1]

        rule = DecisionRule(label=f"before-fork<={near:g}", depth=near,
                            at=lambda s: (y(s) >= WALL_Y_LOW - near) & (y(s) < WALL_Y_LOW),
                            possible=lambda s: y(s) < WALL_Y_LOW)
        return ProtocolSetting(rules=(rule,), options={"near": near}, n_states=12, candidates_per_state=2, chunk=12,
                               hint="raise --candidates or --near")
