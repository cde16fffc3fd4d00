"""A point-mass surrogate of the Avoiding scene: the built-in backend for machines without D3IL's files.

The end effector is a vertical rod of radius 0.01 on two slide joints; the Panda's Cartesian
tracking is modelled as a unit point mass driven by MuJoCo `position` actuators
(force = KP (commanded - q) - KD qdot), so the controller lives inside the physics; 35
physics steps of 1 ms make one 35 ms control step. It is not D3IL's environment: replaying
the 96 recorded setpoint sequences, it stays 19.7 mm (median) from the recorded positions
and 7 replays touch an obstacle (the d3il backend reproduces them to round-off).

PD gains. Fitted on the 96 recorded demonstrations by replaying `des_c_pos[t + 1]` from
`c_pos[0]` at rest and comparing with the recorded `c_pos` on every row: over kp = 150..170
x kd = 6..10 the RMS error is smallest at kp = 150, kd = 8 (RMS 21.97 mm, median 11.96 mm).

Instants. Success, collision and route are judged on the position after the step's physics;
a collision is a rod-obstacle contact at any of the step's physics steps (a `contact` sensor).

Physics state. A row is MuJoCo's mjSTATE_FULLPHYSICS vector followed by qacc_warmstart, so a
restored run continues bit for bit. `mujoco.rollout` does not return the warm start, so the
model carries a `framelinacc` sensor at the rod's origin: with gravity off (the motion is
horizontal) and translation-only joints it equals qacc, which mj_step copies into
qacc_warmstart, exactly.
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from tasks.avoiding_scene import BackendStep, obstacle_table, reset_by_mujoco, warnings_held

ROD_RADIUS = 0.01
START = np.array([0.52493, -0.27974])  # D3IL's reset TCP, rounded
CONTROL_SUBSTEPS = 35
TIMESTEP = 0.001
KP = 150.0
KD = 8.0


def model_xml(l3_radius: float) -> str:
    obstacles = "\n".join(
        f'    <geom name="{name}" type="cylinder" pos="{x} {y} 0" size="{r} 0.05"'
        ' contype="0" conaffinity="1" rgba="0.8 0.2 0.2 1"/>'
        for name, x, y, r, _ in obstacle_table(l3_radius)
    )
    # contype/conaffinity let the rod touch obstacles and nothing else.
    return f"""
<mujoco model="avoiding_pointmass">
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


class PointMassPhysics:
    """The point-mass model and a thread pool stepping batches of full physics states.

    Each row is stepped on its own from its own values, so results do not depend on batch
    composition or thread count.
    """

    name = "pointmass"
    start_xy = START

    def __init__(self, l3_radius: float = 0.025, nthread: int = 2):
        self.l3_radius = float(l3_radius)
        self.model = mujoco.MjModel.from_xml_string(model_xml(l3_radius))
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

    def observed_xy(self, states: np.ndarray) -> np.ndarray:
        return states[:, 1:3].copy()

    def step(self, states: np.ndarray, commanded: np.ndarray) -> BackendStep:
        """Advance (n, state_size) states by CONTROL_SUBSTEPS with position commands (n, 2)."""
        n = states.shape[0]
        if n == 0:
            empty = np.zeros((0, 2))
            return BackendStep(states.copy(), empty, np.zeros(0, dtype=bool), empty, empty, np.zeros(0, dtype=bool))
        with warnings_held():
            mj_states, sensordata = self._pool.rollout(
                self.model,
                self._datas,
                np.ascontiguousarray(states[:, : self.n_mj_state]),
                np.ascontiguousarray(commanded, dtype=np.float64).reshape(n, 1, 2),
                nstep=CONTROL_SUBSTEPS,
                initial_warmstart=np.ascontiguousarray(states[:, self.n_mj_state :]),
            )
        new = np.empty_like(states)
        new[:, : self.n_mj_state] = mj_states[:, -1]
        new[:, self.n_mj_state :] = sensordata[:, -1, self._acceleration][:, :2]
        contact = (sensordata[:, :, self._contact][..., 0] > 0).any(axis=1)
        after = self.positions(new).copy()
        unstable = reset_by_mujoco(states, new, CONTROL_SUBSTEPS, TIMESTEP)
        return BackendStep(new, after, contact, after, after.copy(), unstable)
