"""What the Avoiding task and each of its backends share: the obstacle geometry both build
and the record a backend's step returns (the backend interface's one data type).

Geometry follows D3IL's base constants (metres, x away from the robot, y toward the finish;
float64 expressions as D3IL computes them).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import mujoco
import numpy as np

MID, OFF, Y0, DY = 0.5, 0.075, -0.1, 0.18


def obstacle_table(l3_radius: float) -> list[tuple[str, float, float, float, float]]:
    """(name, x, y, radius, half-height) of the six obstacles; l3_radius for the third row."""
    return [
        ("l1_obs", MID, Y0, 0.03, 0.07),
        ("l2_top_obs", MID - OFF, Y0 + DY, 0.025, 0.1),
        ("l2_bottom_obs", MID + OFF, Y0 + DY, 0.025, 0.1),
        ("l3_top_obs", MID - 2 * OFF, Y0 + 2 * DY, float(l3_radius), 0.1),
        ("l3_mid_obs", MID, Y0 + 2 * DY, float(l3_radius), 0.1),
        ("l3_bottom_obs", MID + 2 * OFF, Y0 + 2 * DY, float(l3_radius), 0.1),
    ]


@dataclass(frozen=True)
class BackendStep:
    """What a backend's step reports for n episodes."""

    states: np.ndarray  # (n, state_size) the new state rows
    check_xy: np.ndarray  # (n, 2) TCP that success is judged on at this step
    contact: np.ndarray  # (n,) rod-obstacle contact that collision is judged on at this step
    after_xy: np.ndarray  # (n, 2) TCP after the step (route labels)
    obs_xy: np.ndarray  # (n, 2) the TCP the policy observes after this step
    unstable: np.ndarray  # (n,) MuJoCo found the simulation unstable during the step and reset it


@contextlib.contextmanager
def warnings_held():
    """MuJoCo's warnings kept from stdout and from MUJOCO_LOG.TXT in the working folder: an unstable step is
    recorded in the tables instead (`reset_by_mujoco`)."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: None)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def reset_by_mujoco(before: np.ndarray, after: np.ndarray, substeps: int, timestep: float) -> np.ndarray:
    """(n,) the rows MuJoCo reset during a step of `substeps`: on a bad state (mjWARN_BADQPOS, BADQVEL,
    BADQACC) mj_step resets the data, time included, so the simulated time (a state row's first entry) fell
    short of what the step advances. Read from time, as `mujoco.rollout` clears the warning counters."""
    return after[:, 0] < before[:, 0] + (substeps - 0.5) * timestep
