"""Kitchen demonstrations: D4RL's, from a local Minari dataset, and a scripted demonstrator.

D4RL data (data.source = "real"): the Minari datasets `D4RL/kitchen/complete-v2`, `partial-v2` and
`mixed-v2` (data.variant complete | partial | mixed; any other variant is taken as a Minari dataset id),
recorded on FrankaKitchen-v1, read from the first of these folders that holds `<dataset id>/data/`:
the data root's `minari/`, $MINARI_DATASETS_PATH, and `~/.minari/datasets` (where `minari download`
puts a dataset when that variable is unset). Nothing is downloaded: on a machine with internet,
`minari download D4RL/kitchen/partial-v2` fetches one (see `missing_dataset_message`).

Scripted demonstrator (data.source = "scripted", and the test datasets): a differential-IK controller
of the end-effector site that pushes the light switch to the left and the slide cabinet door to the
right, in either order (SCRIPTED_ORDERS: demo i takes order i % 2), each push a list of waypoints
relative to the handle's site at reset, jittered per demo by JITTER_M (a named stream). An action is
the damped least-squares joint velocity J^T (J J^T + DAMPING I)^-1 GAIN (target - position) of the 7 arm
joints, clipped to [-1, 1], with the fingers closing; a waypoint is left when within TOLERANCE_M or after
WAYPOINT_STEPS env steps (a push ends against its stop). Two subtasks in two orders: the labels
"light switch>slide cabinet" and "slide cabinet>light switch".
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from slfm_cli.core import rng
from slfm_cli.core.config import ConfigError
from slfm_cli.core.data import DataError, Episode
from tasks.data_root import resolve_data_root
from tasks.kitchen import ACT_DIM, ENV_ID, NOT_DONE, OBS_DIM, SUBTASKS, KitchenSimulator, completion_order

D4RL_DATASETS = {"complete": "D4RL/kitchen/complete-v2", "partial": "D4RL/kitchen/partial-v2",
                 "mixed": "D4RL/kitchen/mixed-v2"}
DEFAULT_VARIANT = "partial"  # its demonstrations include runs through all four targets (see KitchenTask)

SCRIPTED_ORDERS = (("light switch", "slide cabinet"), ("slide cabinet", "light switch"))
# (handle site, waypoints of the end-effector site relative to it at reset, metres): a transit point well in
# front (so the second push starts from the same side whatever the first left the arm in), beside the handle
# on the side it is pushed from, touching it, pushed through, backed off toward the robot
PUSHES = {
    "light switch": ("light_site", ((0.10, -0.25, 0.0), (0.08, -0.12, 0.02), (0.06, 0.0, 0.02), (-0.10, 0.0, 0.0),
                                    (-0.05, -0.20, 0.0))),
    "slide cabinet": ("slide_site", ((-0.12, -0.25, 0.0), (-0.12, -0.15, 0.0), (-0.10, 0.0, 0.0), (0.20, 0.0, 0.0),
                                     (0.10, -0.20, 0.0))),
}
GAIN = 6.0  # 1/s: joint velocity per metre of end-effector error
DAMPING = 1e-3  # m^2, damped least squares
TOLERANCE_M = 0.02
WAYPOINT_STEPS = 30
JITTER_M = 0.005  # the light switch's lever is missed by 1 cm more often than not
MAX_ATTEMPTS = 10


# -- D4RL data --------------------------------------------------------------------------------------

def dataset_id(variant: str) -> str:
    """The Minari dataset id of a data.variant (complete | partial | mixed, or an id itself)."""
    from tasks.datasets import minari_id_ok

    name = D4RL_DATASETS.get(variant, variant)
    if not minari_id_ok(name):
        raise ConfigError(f"data.variant '{variant}' is neither one of {', '.join(D4RL_DATASETS)} nor a Minari "
                          "dataset id (namespace/name-vN)")
    return name


def search_roots(data_root=None) -> list[Path]:
    """The folders a Kitchen dataset is looked for in, in order."""
    roots = [resolve_data_root(data_root) / "minari"]
    if os.environ.get("MINARI_DATASETS_PATH"):
        roots.append(Path(os.environ["MINARI_DATASETS_PATH"]))
    roots.append(Path.home() / ".minari" / "datasets")
    return roots


def missing_dataset_message(name: str, roots: list[Path]) -> str:
    return (f"Minari dataset {name} not found (looked for {name}/data/metadata.json under "
            f"{', '.join(str(r) for r in roots)}); on a machine with internet run `pip install 'minari[hdf5]' "
            f"&& minari download {name}` and copy ~/.minari/datasets/{name} to <data root>/minari/{name}")


def find_dataset(name: str, data_root=None) -> Path:
    """The folder of Minari dataset `name` (the one holding data/), or a DataError saying how to get it."""
    roots = search_roots(data_root)
    for root in roots:
        if (root / name / "data" / "metadata.json").is_file():
            return root / name
    raise DataError(missing_dataset_message(name, roots))


def load_kitchen_demos(variant: str, data_root=None) -> list[Episode]:
    """The episodes of a Kitchen Minari dataset, checked to be FrankaKitchen-v1's (59 observation numbers, 9
    joint velocities)."""
    from tasks.datasets import minari_env_id, open_minari, read_minari

    name = dataset_id(variant)
    folder = find_dataset(name, data_root)
    dataset = open_minari(folder)
    recorded_on = minari_env_id(dataset)
    if recorded_on is not None and recorded_on != ENV_ID:
        raise DataError(f"{folder}: recorded on {recorded_on}, not {ENV_ID}")
    episodes = read_minari(folder, "observation", dataset=dataset)
    if (episodes[0].obs.shape[1], episodes[0].actions.shape[1]) != (OBS_DIM, ACT_DIM):
        raise DataError(f"{folder}: observations of {episodes[0].obs.shape[1]} and actions of "
                        f"{episodes[0].actions.shape[1]} numbers; {ENV_ID} has {OBS_DIM} and {ACT_DIM}")
    return episodes


# -- scripted demonstrator -------------------------------------------------------------------------------

class ScriptedKitchen:
    """One scripted demonstration: `action(env)` on the FrankaKitchen env it drives, None once its script ends."""

    def __init__(self, order: tuple[str, ...], jitter: np.ndarray):
        self.order = tuple(order)
        self.jitter = np.asarray(jitter, dtype=np.float64).reshape(-1, 3)
        self.plan: np.ndarray | None = None
        self.waypoint = 0
        self.steps_at_waypoint = 0

    @staticmethod
    def n_waypoints(order) -> int:
        return sum(len(PUSHES[task][1]) for task in order)

    def _kinematics(self, env):
        """Site positions and the end effector's Jacobian at the current joint positions (MuJoCo's derived
        quantities only; the dynamics recompute them at every step)."""
        import mujoco

        m, d = env.model, env.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        site = m.site("end_effector").id
        jac = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jac, None, site)
        return d.site_xpos[site].copy(), jac[:, :7]

    def action(self, env) -> np.ndarray | None:
        position, jac = self._kinematics(env)
        if self.plan is None:
            self.plan = np.concatenate([env.data.site(PUSHES[task][0]).xpos + np.asarray(PUSHES[task][1])
                                        for task in self.order]) + self.jitter
        error = self.plan[self.waypoint] - position
        if np.linalg.norm(error) < TOLERANCE_M or self.steps_at_waypoint >= WAYPOINT_STEPS:
            self.waypoint, self.steps_at_waypoint = self.waypoint + 1, 0
            if self.waypoint == len(self.plan):
                return None
            error = self.plan[self.waypoint] - position
        self.steps_at_waypoint += 1
        velocity = jac.T @ np.linalg.solve(jac @ jac.T + DAMPING * np.eye(3), GAIN * error)
        return np.concatenate([np.clip(velocity, -1.0, 1.0), [-1.0, -1.0]])


def scripted_controller(demo: int, seed: int, attempt: int = 0) -> ScriptedKitchen:
    """The controller of scripted demo `demo`: order demo % 2, waypoints jittered from stream (seed, demo, attempt)."""
    order = SCRIPTED_ORDERS[demo % len(SCRIPTED_ORDERS)]
    n = 3 * ScriptedKitchen.n_waypoints(order)
    return ScriptedKitchen(order, JITTER_M * rng.normal(seed, demo, attempt, "kitchen/scripted/waypoints", n)[0])


def scripted_kitchen_demos(n: int, seed: int) -> list[Episode]:
    """n scripted demos (demo i resets with seed i), all run together; a demo that does not complete its two
    subtasks in its order is redrawn from its next attempt's jitter."""
    accepted: dict[int, Episode] = {}
    sim = KitchenSimulator(first_seed=0, max_steps=10_000)
    try:
        for attempt in range(MAX_ATTEMPTS):
            pending = np.array([i for i in range(n) if i not in accepted], dtype=np.int64)
            if not len(pending):
                break
            for i, episode in zip(pending, _run_scripted(sim, pending, seed, attempt), strict=True):
                if episode is not None:
                    accepted[int(i)] = episode
    finally:
        sim.close()
    if len(accepted) < n:
        raise RuntimeError(f"scripted Kitchen demonstrator: {n - len(accepted)} demos failed {MAX_ATTEMPTS} attempts")
    return [accepted[i] for i in range(n)]


def _run_scripted(sim: KitchenSimulator, demos: np.ndarray, seed: int, attempt: int) -> list[Episode | None]:
    controllers = [scripted_controller(int(i), seed, attempt) for i in demos]
    sim.restore(sim.initial_state(demos))
    obs, actions = [[sim.observation()[r]] for r in range(len(demos))], [[] for _ in demos]
    running = np.ones(len(demos), dtype=bool)
    while running.any():
        step = np.zeros((len(demos), ACT_DIM))
        for r in np.flatnonzero(running):
            action = controllers[r].action(sim.env(r))
            if action is None:
                running[r] = False
            else:
                step[r] = action
        if not running.any():
            break
        sim.step(step, active=running)
        frame = sim.observation()
        for r in np.flatnonzero(running):
            actions[r].append(step[r])
            obs[r].append(frame[r])
    final = sim.snapshot()
    out: list[Episode | None] = []
    for r, c in enumerate(controllers):
        # the subtasks the script pushes, in its order, and no other
        ok = completion_order(final.completed_step[r]) == ">".join(c.order)
        out.append(Episode(obs=np.asarray(obs[r][:-1]), actions=np.asarray(actions[r])) if ok else None)
    return out


def record_scripted(env, demo: int, seed: int) -> str:
    """Drive a FrankaKitchen-v1 env (wrapped as it may be, e.g. in Minari's DataCollector) through scripted demo
    `demo` from the reset with seed `demo`; returns the order of the subtasks it completed."""
    controller = scripted_controller(demo, seed)
    env.reset(seed=demo)
    completed = np.full(len(SUBTASKS), NOT_DONE)
    steps = 0
    while (action := controller.action(env.unwrapped)) is not None:
        _, _, _, _, info = env.step(action)
        steps += 1
        for task in info["step_task_completions"]:
            completed[SUBTASKS.index(task)] = steps
    return completion_order(completed)
