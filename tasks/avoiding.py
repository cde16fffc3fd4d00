"""The D3IL "Avoiding" task, written once over interchangeable simulator backends.

A rod end effector is pushed from the start through three rows of cylinders (1, 2 and 3
obstacles) to the finish line y > 0.35. As in dm_control, the physics (a backend) and the
task are split: a backend supplies reset, step, observation and snapshot (its state rows);
this module owns what is judged on the TCP positions the backend reports: success,
collision, the step limit, the route labels and the route entropy, for every backend.

Backends (`make_physics`): `d3il` (tasks/avoiding_d3il.py), D3IL's own Panda scene with its
IK controller, reproducing D3IL's environment; `pointmass` (tasks/avoiding_pointmass.py), a
point-mass surrogate that needs no data files. Each backend's `step` reports three things
besides its new state: the *check* TCP and rod-obstacle contact that decide success and
collision this step, the TCP *after* the step (route labels) and the observed TCP the
policy sees. In D3IL the check and the observation describe the state before the step's
physics (one step stale, spec section 6.2); the point mass judges after the step.

Geometry and labels follow D3IL (spec sections 3 and 6.3; metres, x away from the robot,
y toward the finish). Routes: each row of obstacles is a level; the TCP after every step
latches a digit the first time it enters a level's band (L1, L2: |y - y_L| <= 0.03; L3:
y >= y_L3), 2 x 3 x 4 = 24 routes. D3IL's own boundary cases are kept: a position exactly on
an L1/L2 split or on the L3 split x = 0.35 latches the level without a digit, and L3's last
test reads x > 0.35 (D3IL's typo for 0.65), so x = 0.5 and x = 0.65 count as digit 3.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slfm_cli.core.task_contract import BatchState, moving_rows
from tasks.avoiding_scene import DY, MID, OFF, Y0

# Levels, finish line and gaps, from the scene's constants as D3IL computes them.
L1_Y, L2_Y, L3_Y = Y0, Y0 + DY, Y0 + 2 * DY
SUCCESS_Y = Y0 + 2.5 * DY
X_L1 = MID
X_L2A, X_L2B = MID - OFF, MID + OFF
X_L3A, X_L3B, X_L3C = MID - 2 * OFF, MID, MID + 2 * OFF
BAND_HALF_WIDTH = 0.03
MAX_STEPS = 250
N_ROUTES = 24
D3IL_EVAL_MAX_STEPS = 149  # D3IL's evaluation loop fails episodes longer than this (spec 6.4)
UNREACHED = -1  # level not reached
UNLABELLED = -2  # level reached exactly on a split: latched without a digit


def _level_digits(level: int, x: np.ndarray) -> np.ndarray:
    """The digit each x latches at a level (D3IL's tests, E21-E23), UNLABELLED where none."""
    out = np.full(x.shape, UNLABELLED, dtype=np.int64)
    if level == 0:
        out[x < X_L1] = 0
        out[x > X_L1] = 1
    elif level == 1:
        out[x < X_L2A] = 0
        out[(X_L2A < x) & (x < X_L2B)] = 1
        out[x > X_L2B] = 2
    else:
        middle = (X_L3A < x) & (x < X_L3B)
        right = ~middle & (X_L3B < x) & (x < X_L3C)
        out[x < X_L3A] = 0
        out[middle] = 1
        out[right] = 2
        out[~middle & ~right & (x > X_L3A)] = 3
    return out


def latch_route_digits(digits: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """One labelling step: digits (n, 3) (UNREACHED where open), TCP positions xy (n, 2) -> new digits."""
    x, y = xy[:, 0], xy[:, 1]
    new = digits.copy()
    inside = [(y - BAND_HALF_WIDTH <= L1_Y) & (L1_Y <= y + BAND_HALF_WIDTH),
              (y - BAND_HALF_WIDTH <= L2_Y) & (L2_Y <= y + BAND_HALF_WIDTH),
              y >= L3_Y]
    for level in range(3):
        fire = inside[level] & (new[:, level] == UNREACHED)
        new[fire, level] = _level_digits(level, x[fire])
    return new


def label_route(xy: np.ndarray) -> str:
    """The route of a path of TCP positions (T, 2), one row per env step ("01-": L3 not reached)."""
    digits = np.full((1, 3), UNREACHED, dtype=np.int64)
    for row in np.asarray(xy, dtype=np.float64).reshape(-1, 2):
        digits = latch_route_digits(digits, row[None])
    return route_string(digits[0])


def route_string(digits) -> str:
    """Latched level digits as the 3-character route, `-` for a level without a digit."""
    return "".join("-" if d < 0 else str(int(d)) for d in digits)


def route_entropy(routes: Sequence[str], success: Sequence[bool]) -> float:
    """E24: Shannon entropy of the route frequencies of successful rollouts, divided by ln 24."""
    kept = [r for r, s in zip(routes, success, strict=True) if s]
    if not kept:
        return 0.0
    p = np.array(list(Counter(kept).values()), dtype=np.float64) / len(kept)
    return float(-(p * np.log(p)).sum() / math.log(N_ROUTES))


def evaluation_backend(trained: str, trained_l3_radius: float, backend: str | None = None,
                       l3_radius: float | None = None, allow_backend_change: bool = False) -> tuple[str, float]:
    """(backend, l3 radius) an evaluation runs on: the checkpoint's unless asked otherwise.

    A checkpoint from before backends existed says "auto"; all of those were point-mass runs.
    Deploying on another backend than the training one is refused without allow_backend_change.
    """
    from slfm_cli.core.config import BACKENDS, L3_RADII, ConfigError

    trained = "pointmass" if trained == "auto" else trained
    chosen = backend or trained
    if chosen not in BACKENDS:
        raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)}, got '{chosen}'")
    if chosen != trained and not allow_backend_change:
        raise ConfigError(f"checkpoint was trained on the {trained} backend; evaluating it on {chosen} needs "
                          "--allow-backend-change")
    radius = trained_l3_radius if l3_radius is None else float(l3_radius)
    if radius not in L3_RADII:
        raise ConfigError(f"--l3-radius must be one of {L3_RADII}, got {radius}")
    return chosen, radius


def make_physics(backend: str, l3_radius: float = 0.025, data_root: Path | None = None, nthread: int = 2):
    """The named backend; `d3il` reads D3IL's model files from the data root."""
    if backend == "d3il":
        from tasks.avoiding_d3il import D3ILPhysics
        from tasks.data_root import d3il_models_dir

        return D3ILPhysics(d3il_models_dir(data_root), l3_radius=l3_radius, nthread=nthread)
    if backend == "pointmass":
        from tasks.avoiding_pointmass import PointMassPhysics

        return PointMassPhysics(l3_radius=l3_radius, nthread=nthread)
    raise ValueError(f"unknown Avoiding backend '{backend}' (d3il | pointmass)")


@dataclass
class AvoidingState(BatchState):
    """Everything needed to continue a batch of episodes bit for bit; axis 0 is the batch."""

    physics: np.ndarray  # (n, state_size) float64, the backend's rows
    commanded: np.ndarray  # (n, 2) float64
    observed: np.ndarray  # (n, 2) the TCP the policy observed last
    steps: np.ndarray  # (n,) int64
    done: np.ndarray  # (n,) bool
    success: np.ndarray  # (n,) bool
    collision: np.ndarray  # (n,) bool
    route_digits: np.ndarray  # (n, 3) int64, UNREACHED where not latched, UNLABELLED on a split
    unstable: np.ndarray  # (n,) bool, ended by a simulator instability (a failure, never a success)

    def repeat(self, k: int) -> AvoidingState:
        """Each row repeated k times in place: rows [a, b] -> [a]*k + [b]*k."""
        return self._map(lambda a: np.repeat(a, k, axis=0))


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray  # (n, 4) [des_x, des_y, c_x, c_y]
    done: np.ndarray  # (n,) episode over (success, collision or truncation)
    success: np.ndarray  # (n,)
    collision: np.ndarray  # (n,)
    truncated: np.ndarray  # (n,) reached MAX_STEPS without success, collision or instability
    newly_done: np.ndarray  # (n,) ended at this step
    steps: np.ndarray  # (n,) control steps taken


class AvoidingEnv:
    """A batch of Avoiding episodes advanced together on one backend; finished episodes stay frozen."""

    POSITION = slice(2, 4)  # the observed TCP inside an observation frame

    def __init__(self, n_envs: int, physics=None):
        if physics is None:
            from tasks.avoiding_pointmass import PointMassPhysics

            physics = PointMassPhysics()
        self.physics = physics
        self._state = self._initial_state(int(n_envs))

    def _initial_state(self, n: int) -> AvoidingState:
        rows = self.physics.initial_states(n)
        return AvoidingState(
            physics=rows,
            commanded=np.tile(self.physics.start_xy, (n, 1)),
            observed=self.physics.observed_xy(rows),
            steps=np.zeros(n, dtype=np.int64),
            done=np.zeros(n, dtype=bool),
            success=np.zeros(n, dtype=bool),
            collision=np.zeros(n, dtype=bool),
            route_digits=np.full((n, 3), UNREACHED, dtype=np.int64),
            unstable=np.zeros(n, dtype=bool),
        )

    def initial_state(self, episodes) -> AvoidingState:
        """The reset state of a batch of episodes (every Avoiding episode starts alike)."""
        return self._initial_state(len(episodes))

    @property
    def n_envs(self) -> int:
        return len(self._state)

    def reset(self) -> np.ndarray:
        self._state = self._initial_state(self.n_envs)
        return self.observation()

    def observation(self) -> np.ndarray:
        """(n, 4) [des_x, des_y, c_x, c_y]: the commanded position and the observed TCP."""
        return np.concatenate([self._state.commanded, self._state.observed], axis=1)

    def positions(self) -> np.ndarray:
        return self._state.observed.copy()

    def commanded(self) -> np.ndarray:
        return self._state.commanded.copy()

    def steps(self) -> np.ndarray:
        return self._state.steps.copy()

    def done(self) -> np.ndarray:
        return self._state.done.copy()

    def live(self) -> np.ndarray:
        return ~self._state.done

    def success(self) -> np.ndarray:
        return self._state.success.copy()

    def collision(self) -> np.ndarray:
        return self._state.collision.copy()

    def unstable(self) -> np.ndarray:
        return self._state.unstable.copy()

    def routes(self) -> list[str]:
        return [route_string(row) for row in self._state.route_digits]

    def snapshot(self) -> AvoidingState:
        return self._state.copy()

    def close(self) -> None:
        """Nothing of its own to free: the physics is its evaluation's (closed there)."""

    def restore(self, state: AvoidingState) -> None:
        self._state = state.copy()

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Apply per-env changes of the commanded position (n, 2); done envs ignore theirs.

        `active` (n,) bool holds back the rows that are False for this step (they neither
        move nor count a step), so a protocol can pause some episodes while others go on.
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.n_envs, 2):
            raise ValueError(f"actions must have shape ({self.n_envs}, 2), got {actions.shape}")
        return self.step_to(self._state.commanded + actions, active)

    def step_to(self, setpoints: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """One env step toward absolute commanded positions (n, 2) (a replay's setpoints).

        Success (check TCP past the finish line) wins over a collision judged at the same
        step; both are judged only while the episode runs, as in D3IL. A step the simulator found
        unstable (MuJoCo reset it) ends the episode as a failure marked `unstable`, its state left
        as before the step rather than the reset's.
        """
        setpoints = np.asarray(setpoints, dtype=np.float64)
        if setpoints.shape != (self.n_envs, 2):
            raise ValueError(f"setpoints must have shape ({self.n_envs}, 2), got {setpoints.shape}")
        s = self._state
        live = moving_rows(setpoints, s.done, active, "setpoints")
        commanded = setpoints[live]
        out = self.physics.step(s.physics[live], commanded)
        bad = out.unstable
        s.physics[live] = np.where(bad[:, None], s.physics[live], out.states)
        s.commanded[live] = commanded
        s.observed[live] = np.where(bad[:, None], s.observed[live], out.obs_xy)
        s.steps[live] += 1
        s.route_digits[live] = np.where(bad[:, None], s.route_digits[live],
                                        latch_route_digits(s.route_digits[live], out.after_xy))
        reached = (out.check_xy[:, 1] > SUCCESS_Y) & ~bad
        s.success[live] = reached
        s.collision[live] = out.contact & ~reached & ~bad
        s.unstable[live] = bad
        newly_done = np.zeros(self.n_envs, dtype=bool)
        newly_done[live] = reached | out.contact | bad | (s.steps[live] >= MAX_STEPS)
        s.done |= newly_done
        return StepResult(
            obs=self.observation(),
            done=s.done.copy(),
            success=s.success.copy(),
            collision=s.collision.copy(),
            truncated=s.done & ~s.success & ~s.collision & ~s.unstable,
            newly_done=newly_done,
            steps=s.steps.copy(),
        )
