"""Forks: a point agent crosses a wall through one of three gaps to reach a goal beyond it.

The arena is x in [-1, 1], y in [0, 1.2]. The wall fills WALL_Y_LOW <= y <= WALL_Y_HIGH except three gaps of
half-width GAP_HALF_WIDTH centred at GAPS (left, middle, right); the goal is a disc of radius GOAL_RADIUS at
GOAL. The agent starts at y = START_Y, x uniform in [-START_SPREAD, START_SPREAD] (drawn from the env's
generator, seeded by the reset seed: the only random number of an episode). Observation: x, y, vx, vy.
Action: a commanded velocity in [-1, 1]^2 (times SPEED), which the agent's velocity follows as a first-order
lag of time constant LAG_S; an env step is DT seconds. The wall stops the agent: a step that would enter
the wall outside a gap ends at the wall's face with the vertical velocity zeroed, and inside a gap the
agent's x stays within it. Reaching the goal ends the episode (terminated, info["is_success"] = True);
gymnasium's time limit ends it after MAX_STEPS.

Every number is float64 numpy arithmetic in a fixed order: an episode is a pure function of its reset
seed and its actions.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

GAPS = {"left": -0.6, "middle": 0.0, "right": 0.6}
GAP_HALF_WIDTH = 0.1
WALL_Y_LOW, WALL_Y_HIGH = 0.575, 0.625
GOAL = np.array([0.0, 1.1])
GOAL_RADIUS = 0.08
START_Y = 0.05
START_SPREAD = 0.05
SPEED = 0.6  # units/s at a full action
LAG_S = 0.15
DT = 0.1
MAX_STEPS = 80
X_LIMIT, Y_LIMIT = 1.0, 1.2


def gap_at(x: float) -> str | None:
    """The gap whose opening holds x, None where the wall is solid."""
    for name, centre in GAPS.items():
        if abs(x - centre) <= GAP_HALF_WIDTH:
            return name
    return None


class ForksEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self._p = np.zeros(2)
        self._v = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._p, self._v])

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self._p = np.array([self.np_random.uniform(-START_SPREAD, START_SPREAD), START_Y])
        self._v = np.zeros(2)
        return self._obs(), {"is_success": False}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._v = self._v + (SPEED * action - self._v) * (1.0 - math.exp(-DT / LAG_S))
        p = self._p + self._v * DT
        p[0] = min(max(p[0], -X_LIMIT), X_LIMIT)
        p[1] = min(max(p[1], 0.0), Y_LIMIT)
        below, inside = self._p[1] < WALL_Y_LOW, WALL_Y_LOW <= self._p[1] <= WALL_Y_HIGH
        if below and p[1] >= WALL_Y_LOW:
            # where the step crosses the wall's face decides whether it passes a gap
            t = (WALL_Y_LOW - self._p[1]) / (p[1] - self._p[1])
            if gap_at(self._p[0] + t * (p[0] - self._p[0])) is None:
                p[1], self._v[1] = WALL_Y_LOW - 1e-6, 0.0
        elif inside and p[1] <= WALL_Y_HIGH:
            gap = gap_at(self._p[0])
            if gap is not None:
                p[0] = min(max(p[0], GAPS[gap] - GAP_HALF_WIDTH), GAPS[gap] + GAP_HALF_WIDTH)
        self._p = p
        success = bool(np.linalg.norm(self._p - GOAL) <= GOAL_RADIUS)
        return self._obs(), float(success), success, False, {"is_success": success}
