"""The D3IL "Avoiding" task in MuJoCo: a rod pushed through three rows of cylinders.

Geometry follows D3IL (metres, x is depth away from the robot, the robot travels toward +y):
six static cylinders in rows of 1, 2 and 3; the end effector is a vertical rod of radius
0.01 on two slide joints. The Panda's Cartesian tracking is modelled as a unit point mass
driven by MuJoCo `position` actuators (force = KP (commanded - q) - KD qdot), so the
controller lives inside the physics; 35 physics steps of 1 ms make one 35 ms control step.

PD gains. Fitted on the 96 recorded demonstrations by replaying `des_c_pos[t + 1]` (the
command in force between rows t and t + 1, as in this environment) from `c_pos[0]` at rest,
and comparing the simulated position with the recorded `c_pos` on every row. Over the grid
kp = 150..170 (step 2) x kd = 6..10 (step 0.5) the RMS error is smallest at kp = 150,
kd = 8: RMS 21.97 mm, median 11.96 mm (kp = 160, kd = 8 gives 22.04 / 11.61 mm). The
residual is dominated by what a PD law cannot express: the Panda's start-up transient and
rows where the arm stalls at its workspace edge while the command runs on.

Episodes start at rest at START, succeed when the actual y exceeds SUCCESS_Y and end on a
MuJoCo contact between the rod and any obstacle (a `contact` sensor read at every substep;
collision wins over success in the same control step) or after MAX_STEPS control steps.

Routes. Each row of obstacles is a level; the actual position after every control step
latches a digit the first time it enters a level's band: L1 (|y + 0.10| <= 0.03) gives 0/1
for x left/right of 0.5, L2 (|y - 0.08| <= 0.03) gives 0/1/2 split at 0.425 and 0.575, L3
(first y >= 0.26) gives 0..3 split at 0.35, 0.5 and 0.65; 2 x 3 x 4 = 24 routes. A position
exactly on a split counts to the right-hand side.

Physics state. A row of a physics state array is MuJoCo's mjSTATE_FULLPHYSICS vector
followed by qacc_warmstart, so a restored run continues bit for bit. `mujoco.rollout` does
not return the warm start, so the model carries a `framelinacc` sensor at the rod's origin:
with gravity off (the motion is horizontal, gravity does no work) and translation-only
joints it equals qacc, which mj_step copies into qacc_warmstart, exactly.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, fields

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

# (x, y, radius) of the six static cylinders, row by row.
OBSTACLES = np.array(
    [
        [0.500, -0.10, 0.030],
        [0.425, 0.08, 0.025],
        [0.575, 0.08, 0.025],
        [0.350, 0.26, 0.025],
        [0.500, 0.26, 0.025],
        [0.650, 0.26, 0.025],
    ]
)
ROD_RADIUS = 0.01
START = np.array([0.52493, -0.27974])
SUCCESS_Y = 0.35
MAX_STEPS = 250
CONTROL_SUBSTEPS = 35
TIMESTEP = 0.001
KP = 150.0
KD = 8.0
N_ROUTES = 24

# Route levels: band test on y, then the x splits that number the gaps of that row.
L1_Y, L2_Y, L3_Y, BAND_HALF_WIDTH = -0.10, 0.08, 0.26, 0.03
L1_SPLITS = np.array([0.5])
L2_SPLITS = np.array([0.425, 0.575])
L3_SPLITS = np.array([0.35, 0.5, 0.65])
UNREACHED = -1


def _model_xml() -> str:
    obstacles = "\n".join(
        f'    <geom name="obstacle_{i}" type="cylinder" pos="{x} {y} 0" size="{r} 0.05"'
        ' contype="0" conaffinity="1" rgba="0.8 0.2 0.2 1"/>'
        for i, (x, y, r) in enumerate(OBSTACLES)
    )
    # contype/conaffinity let the rod touch obstacles and nothing else.
    return f"""
<mujoco model="d3il_avoiding">
  <option timestep="{TIMESTEP}" gravity="0 0 0"/>
  <worldbody>
{obstacles}
    <body name="rod">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="rod" type="cylinder" size="{ROD_RADIUS} 0.05" mass="1" contype="1" conaffinity="0"/>
      <site name="rod_origin"/>
    </body>
  </worldbody>
  <actuator>
    <position name="x" joint="x" kp="{KP}" kv="{KD}"/>
    <position name="y" joint="y" kp="{KP}" kv="{KD}"/>
  </actuator>
  <sensor>
    <contact name="rod_contact" geom1="rod" data="found"/>
    <framelinacc name="rod_acceleration" objtype="site" objname="rod_origin"/>
  </sensor>
</mujoco>
"""


MODEL_XML = _model_xml()


def _digit(x: float, splits: np.ndarray) -> int:
    return int(np.searchsorted(splits, x, side="right"))


def label_route(xy: np.ndarray) -> str:
    """The route of a path of actual positions (T, 2), one row per control step.

    Three characters, one per level, '-' for a level never reached (e.g. "01-").
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    digits = [UNREACHED] * 3
    for x, y in xy:
        if digits[0] == UNREACHED and abs(y - L1_Y) <= BAND_HALF_WIDTH:
            digits[0] = _digit(x, L1_SPLITS)
        if digits[1] == UNREACHED and abs(y - L2_Y) <= BAND_HALF_WIDTH:
            digits[1] = _digit(x, L2_SPLITS)
        if digits[2] == UNREACHED and y >= L3_Y:
            digits[2] = _digit(x, L3_SPLITS)
    return route_string(digits)


def route_string(digits) -> str:
    """Latched level digits as the 3-character route, `-` for a level not reached."""
    return "".join("-" if d == UNREACHED else str(int(d)) for d in digits)


def latch_route_digits(digits: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Batched label_route step: digits (n, 3) with UNREACHED, positions xy (n, 2) -> new digits."""
    x, y = xy[:, 0], xy[:, 1]
    new = digits.copy()
    levels = [
        (np.abs(y - L1_Y) <= BAND_HALF_WIDTH, L1_SPLITS),
        (np.abs(y - L2_Y) <= BAND_HALF_WIDTH, L2_SPLITS),
        (y >= L3_Y, L3_SPLITS),
    ]
    for level, (inside, splits) in enumerate(levels):
        fire = inside & (new[:, level] == UNREACHED)
        new[fire, level] = np.searchsorted(splits, x[fire], side="right")
    return new


def route_entropy(routes: Sequence[str], success: Sequence[bool]) -> float:
    """Shannon entropy of the route frequencies of successful rollouts, divided by ln 24."""
    kept = [r for r, s in zip(routes, success, strict=True) if s]
    if not kept:
        return 0.0
    p = np.array(list(Counter(kept).values()), dtype=np.float64) / len(kept)
    return float(-(p * np.log(p)).sum() / math.log(N_ROUTES))


class AvoidingPhysics:
    """The MuJoCo model and a thread pool stepping batches of full physics states.

    A state row is [mjSTATE_FULLPHYSICS | qacc_warmstart]; each row is stepped on its own
    from its own values, so results do not depend on batch composition or thread count.
    """

    def __init__(self, nthread: int = 2):
        self.model = mujoco.MjModel.from_xml_string(MODEL_XML)
        self.nthread = int(nthread)
        self._datas = [mujoco.MjData(self.model) for _ in range(max(1, self.nthread))]
        self._pool = mj_rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        self.n_mj_state = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.state_size = self.n_mj_state + self.model.nv
        self._contact = self._sensor_slice("rod_contact")
        self._acceleration = self._sensor_slice("rod_acceleration")

    def _sensor_slice(self, name: str) -> slice:
        sensor = self.model.sensor(name)
        start = int(sensor.adr[0])
        return slice(start, start + int(sensor.dim[0]))

    def close(self) -> None:
        self._pool.close()

    def initial_states(self, n: int, xy=START) -> np.ndarray:
        """n states at rest at xy (2,) or (n, 2), time zero, zero warm start."""
        states = np.zeros((n, self.state_size))
        states[:, 1:3] = np.broadcast_to(np.asarray(xy, dtype=np.float64), (n, 2))
        return states

    def positions(self, states: np.ndarray) -> np.ndarray:
        return states[:, 1:3]

    def velocities(self, states: np.ndarray) -> np.ndarray:
        return states[:, 3:5]

    def step(self, states: np.ndarray, commanded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance (n, state_size) states by CONTROL_SUBSTEPS with controls commanded (n, 2).

        Returns the new states and, per row, whether the rod touched an obstacle at any substep.
        """
        n = states.shape[0]
        if n == 0:
            return states.copy(), np.zeros(0, dtype=bool)
        mj_states, sensordata = self._pool.rollout(
            self.model,
            self._datas,
            np.ascontiguousarray(states[:, : self.n_mj_state]),
            np.ascontiguousarray(commanded, dtype=np.float64).reshape(n, 1, 2),
            nstep=CONTROL_SUBSTEPS,
            initial_warmstart=np.ascontiguousarray(states[:, self.n_mj_state :]),
        )
        new_states = np.empty_like(states)
        new_states[:, : self.n_mj_state] = mj_states[:, -1]
        new_states[:, self.n_mj_state :] = sensordata[:, -1, self._acceleration][:, :2]
        contact = (sensordata[:, :, self._contact][..., 0] > 0).any(axis=1)
        return new_states, contact


@dataclass
class AvoidingState:
    """Everything needed to continue a batch of episodes bit for bit; axis 0 is the batch."""

    physics: np.ndarray  # (n, state_size) float64
    commanded: np.ndarray  # (n, 2) float64
    steps: np.ndarray  # (n,) int64
    done: np.ndarray  # (n,) bool
    success: np.ndarray  # (n,) bool
    collision: np.ndarray  # (n,) bool
    route_digits: np.ndarray  # (n, 3) int64, UNREACHED where not latched

    def __len__(self) -> int:
        return self.physics.shape[0]

    def _map(self, fn) -> AvoidingState:
        return AvoidingState(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})

    def take(self, indices) -> AvoidingState:
        """A copy holding the rows at indices (an index array or boolean mask)."""
        return self._map(lambda a: a[np.asarray(indices)].copy())

    def repeat(self, k: int) -> AvoidingState:
        """Each row repeated k times in place: rows [a, b] -> [a]*k + [b]*k."""
        return self._map(lambda a: np.repeat(a, k, axis=0))

    def copy(self) -> AvoidingState:
        return self._map(np.copy)

    @staticmethod
    def concatenate(states: Sequence[AvoidingState]) -> AvoidingState:
        names = [f.name for f in fields(AvoidingState)]
        return AvoidingState(**{n: np.concatenate([getattr(s, n) for s in states]) for n in names})


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray  # (n, 4) [des_x, des_y, c_x, c_y]
    done: np.ndarray  # (n,) episode over (success, collision or truncation)
    success: np.ndarray  # (n,)
    collision: np.ndarray  # (n,)
    truncated: np.ndarray  # (n,) reached MAX_STEPS without success or collision
    newly_done: np.ndarray  # (n,) ended at this step
    steps: np.ndarray  # (n,) control steps taken


class AvoidingEnv:
    """A batch of Avoiding episodes advanced together; finished episodes stay frozen."""

    def __init__(self, n_envs: int, physics: AvoidingPhysics | None = None):
        self.physics = physics if physics is not None else AvoidingPhysics()
        self._state = self._initial_state(int(n_envs))

    def _initial_state(self, n: int) -> AvoidingState:
        return AvoidingState(
            physics=self.physics.initial_states(n),
            commanded=np.tile(START, (n, 1)),
            steps=np.zeros(n, dtype=np.int64),
            done=np.zeros(n, dtype=bool),
            success=np.zeros(n, dtype=bool),
            collision=np.zeros(n, dtype=bool),
            route_digits=np.full((n, 3), UNREACHED, dtype=np.int64),
        )

    @property
    def n_envs(self) -> int:
        return len(self._state)

    def reset(self) -> np.ndarray:
        self._state = self._initial_state(self.n_envs)
        return self.observation()

    def observation(self) -> np.ndarray:
        return np.concatenate([self._state.commanded, self.positions()], axis=1)

    def positions(self) -> np.ndarray:
        return self.physics.positions(self._state.physics).copy()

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

    def routes(self) -> list[str]:
        return [route_string(row) for row in self._state.route_digits]

    def snapshot(self) -> AvoidingState:
        return self._state.copy()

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
        s = self._state
        moving = ~s.done if active is None else ~s.done & np.asarray(active, dtype=bool)
        live = np.flatnonzero(moving)
        commanded = s.commanded[live] + actions[live]
        new_physics, contact = self.physics.step(s.physics[live], commanded)
        s.physics[live] = new_physics
        s.commanded[live] = commanded
        s.steps[live] += 1
        s.route_digits[live] = latch_route_digits(s.route_digits[live], self.physics.positions(new_physics))
        s.collision[live] = contact
        s.success[live] = ~contact & (self.physics.positions(new_physics)[:, 1] > SUCCESS_Y)
        newly_done = np.zeros(self.n_envs, dtype=bool)
        newly_done[live] = s.collision[live] | s.success[live] | (s.steps[live] >= MAX_STEPS)
        s.done |= newly_done
        return StepResult(
            obs=self.observation(),
            done=s.done.copy(),
            success=s.success.copy(),
            collision=s.collision.copy(),
            truncated=s.done & ~s.success & ~s.collision,
            newly_done=newly_done,
            steps=s.steps.copy(),
        )
