"""D4RL Kitchen on gymnasium-robotics' FrankaKitchen-v1 (MuJoCo), batched.

The scene: a 9-DoF Franka (7 arm joints, 2 fingers) in front of a kitchen with seven subtasks
(SUBTASKS): turn the bottom or top burner's knob, flip the light switch, open the slide cabinet, the
hinge cabinet or the microwave, move the kettle. A subtask is completed at the first env step after
which its joints lie within 0.3 (the env's BONUS_THRESH, Euclidean) of their goal, and stays completed.
Actions are joint velocities in [-1, 1]; an env step is 40 MuJoCo steps of 2 ms (12.5 Hz). The
observation (59 numbers) is the env's `observation`: robot joint positions (9) and velocities (9),
then the kitchen objects' joint positions (21) and velocities (20), with the env's uniform observation
noise (ratios 0.01 robot, 0.0005 objects), drawn from the env's generator seeded by the reset seed.

The protocol (the paper's Kitchen diagnostic): 500-step rollouts (MAX_STEPS; gymnasium's 280-step
limit is not used), scored by the number of the 7 subtasks completed and the four-target score (how
many of FOUR_TARGETS: microwave, kettle, bottom burner, light switch, those of D4RL's partial and mixed
datasets); success is all four targets done. Episode e resets with seed first_seed + e: the paper's
"eight environments, seed offsets 0, 8 and 16" are reset seeds 0..23, episodes 0..23 at first_seed 0
(tasks/kitchen_report.py groups them back by offset). An episode ends after MAX_STEPS env steps or
when all seven subtasks are done (the env's own termination).

Outcome label: the order in which the episode completed its subtasks, e.g. "microwave>kettle" ("none"
before the first); subtasks completed in the same env step are listed in SUBTASKS order (the env
reports them as a set, whose iteration order is Python's string hashing).

Snapshot/restore is exact without replay: a state row holds MuJoCo's full integration state
(mj_getState with mjSTATE_INTEGRATION: time, qpos, qvel, actuator state, controls, warm start, ...),
the robot's last observed joint positions (the env turns a velocity action into a position target
from them), the state of the env's observation-noise generator (PCG64), the last observation and the
completion steps; restore writes them into any simulator of the pool and sets the env's task
bookkeeping (tasks_to_complete, episode_task_completions) to match (tests/test_kitchen.py checks that a
restored row continues bit for bit).

gymnasium-robotics 1.4.2 (its latest release) cannot build FrankaKitchen-v1 on mujoco 4.1.0:
its joint getters test `jnt_type in (mjJNT_HINGE, mjJNT_SLIDE)` on a numpy integer, and the
pybind11 enums of this mujoco compare unequal to numpy integers when the enum is the left operand
(as `in` puts it), so every hinge joint fails an assertion. Upstream fixed it after the release
(Farama-Foundation/Gymnasium-Robotics#330: compare int(jnt_type)); `ensure_joint_access` installs
the same four functions when, and only when, the installed ones fail on a one-hinge model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slfm_cli.core.task_contract import BatchState, moving_rows

ENV_ID = "FrankaKitchen-v1"
MAX_STEPS = 500
OBS_DIM = 59
ACT_DIM = 9
POSITION = slice(0, 7)  # the arm's 7 joint angles (rad): what paths and branch separations measure
# The env's subtasks in its own order (gymnasium_robotics.envs.franka_kitchen.kitchen_env.OBS_ELEMENT_GOALS)
SUBTASKS = ("bottom burner", "top burner", "light switch", "slide cabinet", "hinge cabinet", "microwave", "kettle")
FOUR_TARGETS = ("microwave", "kettle", "bottom burner", "light switch")
_TARGET_COLUMNS = np.array([SUBTASKS.index(t) for t in FOUR_TARGETS])
NOT_DONE = -1
NO_SUBTASK = "none"


def subtask_column(name: str) -> str:
    """The per-episode column holding the env step at which a subtask was completed (-1: never)."""
    return "done_step_" + name.replace(" ", "_")


def completion_order(completed_step: np.ndarray) -> str:
    """The outcome label of one row of completion steps (7,): subtasks by completion step, ties in SUBTASKS order."""
    done = [(int(s), i) for i, s in enumerate(completed_step) if s != NOT_DONE]
    return ">".join(SUBTASKS[i] for _, i in sorted(done)) or NO_SUBTASK


# -- mujoco 4 and gymnasium-robotics 1.4.2 -------------------------------------------------------------

_ONE_HINGE = "<mujoco><worldbody><body><joint name='hinge' type='hinge'/><geom size='0.1'/></body></worldbody></mujoco>"
_QPOS_WIDTH = {0: 7, 1: 4}  # free, ball; hinge and slide joints have one coordinate
_QVEL_WIDTH = {0: 6, 1: 3}


def _joint(model, name: str):
    import mujoco

    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if joint == -1:
        raise ValueError(f"Joint with name '{name}' is not part of the model!")
    return joint, int(model.jnt_type[joint])


def _get_joint_qpos(model, data, name):
    joint, kind = _joint(model, name)
    start = model.jnt_qposadr[joint]
    return data.qpos[start:start + _QPOS_WIDTH.get(kind, 1)].copy()


def _get_joint_qvel(model, data, name):
    joint, kind = _joint(model, name)
    start = model.jnt_dofadr[joint]
    return data.qvel[start:start + _QVEL_WIDTH.get(kind, 1)].copy()


def _set_joint_qpos(model, data, name, value):
    joint, kind = _joint(model, name)
    start = model.jnt_qposadr[joint]
    data.qpos[start:start + _QPOS_WIDTH.get(kind, 1)] = value


def _set_joint_qvel(model, data, name, value):
    joint, kind = _joint(model, name)
    start = model.jnt_dofadr[joint]
    data.qvel[start:start + _QVEL_WIDTH.get(kind, 1)] = value


def joint_access_broken() -> bool:
    """Whether the installed gymnasium-robotics fails to read a hinge joint under the installed mujoco."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    model = mujoco.MjModel.from_xml_string(_ONE_HINGE)
    data = mujoco.MjData(model)
    try:
        mujoco_utils.get_joint_qpos(model, data, "hinge")
    except AssertionError:
        return True
    return False


def ensure_joint_access() -> None:
    """Install upstream's fixed joint getters and setters where the installed ones are broken (see the module
    docstring); a no-op on a gymnasium-robotics that reads joints correctly."""
    from gymnasium_robotics.utils import mujoco_utils

    if joint_access_broken():
        mujoco_utils.get_joint_qpos, mujoco_utils.get_joint_qvel = _get_joint_qpos, _get_joint_qvel
        mujoco_utils.set_joint_qpos, mujoco_utils.set_joint_qvel = _set_joint_qpos, _set_joint_qvel


def make_kitchen_env():
    """One FrankaKitchen-v1 env with all seven subtasks (the registered defaults), without gymnasium's wrappers
    (its 280-step limit among them: the protocol counts its own steps)."""
    import gymnasium as gym
    import gymnasium_robotics

    ensure_joint_access()
    gym.register_envs(gymnasium_robotics)
    return gym.make(ENV_ID).unwrapped


def simulator_version() -> str:
    from importlib.metadata import version

    return f"gymnasium-robotics {version('gymnasium-robotics')}, mujoco {version('mujoco')}"


# -- states ------------------------------------------------------------------------------------------

_MASK64 = (1 << 64) - 1


def _rng_words(generator: np.random.Generator) -> np.ndarray:
    """A PCG64 generator's state as 6 uint64 words (state and increment split in halves, then the cached
    32-bit draw)."""
    s = generator.bit_generator.state
    if s["bit_generator"] != "PCG64":
        raise TypeError(f"FrankaKitchen's noise generator is {s['bit_generator']}, not PCG64")
    state, inc = s["state"]["state"], s["state"]["inc"]
    return np.array([state >> 64, state & _MASK64, inc >> 64, inc & _MASK64, s["has_uint32"], s["uinteger"]],
                    dtype=np.uint64)


def _set_rng_words(generator: np.random.Generator, words: np.ndarray) -> None:
    w = [int(x) for x in words]
    generator.bit_generator.state = {"bit_generator": "PCG64",
                                     "state": {"state": (w[0] << 64) | w[1], "inc": (w[2] << 64) | w[3]},
                                     "has_uint32": w[4], "uinteger": w[5]}


@dataclass
class KitchenState(BatchState):
    """Everything needed to continue a batch of Kitchen episodes bit for bit; axis 0 is the batch."""

    reset_seed: np.ndarray  # (n,) int64
    physics: np.ndarray  # (n, mj_stateSize(INTEGRATION)) float64
    last_robot_qpos: np.ndarray  # (n, 9) the noisy joint positions the next velocity action is added to
    noise_rng: np.ndarray  # (n, 6) uint64, the observation-noise generator (see _rng_words)
    obs: np.ndarray  # (n, 59) the last observation
    steps: np.ndarray  # (n,) int64
    done: np.ndarray  # (n,) bool
    completed_step: np.ndarray  # (n, 7) int64, env step at which each of SUBTASKS was completed, NOT_DONE = not yet


    @property
    def completed(self) -> np.ndarray:
        """(n,) how many of the seven subtasks each row has completed."""
        return (self.completed_step != NOT_DONE).sum(1)

    @property
    def four_target(self) -> np.ndarray:
        """(n,) how many of FOUR_TARGETS each row has completed."""
        return (self.completed_step[:, _TARGET_COLUMNS] != NOT_DONE).sum(1)

    @property
    def success(self) -> np.ndarray:
        return self.four_target == len(FOUR_TARGETS)

    def orders(self) -> list[str]:
        return [completion_order(row) for row in self.completed_step]


@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray  # (n, 59)
    done: np.ndarray
    success: np.ndarray
    steps: np.ndarray


class KitchenSimulator:
    """A batch of FrankaKitchen-v1 episodes advanced together; finished episodes stay frozen.

    Row r runs on the pool's r-th env; restore writes each row's state into it (any env continues any
    row exactly, see the module docstring), so a protocol's branches cost no replay. Resets run on a
    scratch env of their own: `initial_state` leaves the batch being stepped as it is."""

    POSITION = POSITION

    def __init__(self, first_seed: int = 0, max_steps: int = MAX_STEPS):
        if not 1 <= max_steps <= 100_000:
            raise ValueError("max_steps must lie in [1, 100000]")
        self.first_seed, self.max_steps = int(first_seed), int(max_steps)
        self.name = ENV_ID
        self._envs: list = []
        self._scratch = None  # the env resets run on, so that making initial states leaves the batch's rows alone
        self._state = self._empty(0)

    def _env(self, row: int):
        while len(self._envs) <= row:
            self._envs.append(make_kitchen_env())
        return self._envs[row]

    def _reset_env(self):
        if self._scratch is None:
            self._scratch = make_kitchen_env()
        return self._scratch

    def _empty(self, n: int) -> KitchenState:
        import mujoco

        size = mujoco.mj_stateSize(self._reset_env().model, mujoco.mjtState.mjSTATE_INTEGRATION) if n else 0
        return KitchenState(reset_seed=np.zeros(n, dtype=np.int64), physics=np.zeros((n, size)),
                            last_robot_qpos=np.zeros((n, 9)), noise_rng=np.zeros((n, 6), dtype=np.uint64),
                            obs=np.zeros((n, OBS_DIM)), steps=np.zeros(n, dtype=np.int64),
                            done=np.zeros(n, dtype=bool), completed_step=np.full((n, len(SUBTASKS)), NOT_DONE))

    def _read(self, env, state: KitchenState, r: int) -> None:
        """Row r of state from env's simulation (after a reset or a step)."""
        import mujoco

        mujoco.mj_getState(env.model, env.data, state.physics[r], mujoco.mjtState.mjSTATE_INTEGRATION)
        state.last_robot_qpos[r] = env.robot_env._last_robot_qpos
        state.noise_rng[r] = _rng_words(env.robot_env.np_random)

    def _write(self, env, state: KitchenState, r: int) -> None:
        """env continues row r of state."""
        import mujoco

        mujoco.mj_setState(env.model, env.data, state.physics[r], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(env.model, env.data)  # positions of bodies and sites, for a demonstrator or a render
        env.robot_env._last_robot_qpos = state.last_robot_qpos[r].copy()
        _set_rng_words(env.robot_env.np_random, state.noise_rng[r])
        done = [SUBTASKS[i] for i in np.argsort(state.completed_step[r], kind="stable")
                if state.completed_step[r, i] != NOT_DONE]
        env.tasks_to_complete = set(env.goal) - set(done)
        env.episode_task_completions = [t for t in done if t in env.goal]
        env.step_task_completions = []

    def initial_state(self, episodes) -> KitchenState:
        """Fresh episodes; episode e resets with seed first_seed + e."""
        seeds = self.first_seed + np.asarray(episodes, dtype=np.int64)
        state = self._empty(len(seeds))
        state.reset_seed[:] = seeds
        env = self._reset_env()
        for r, seed in enumerate(seeds):
            obs, _ = env.reset(seed=int(seed))
            state.obs[r] = obs["observation"]
            self._read(env, state, r)
        return state

    def snapshot(self) -> KitchenState:
        return self._state.copy()

    def restore(self, state: KitchenState) -> None:
        state = state.copy()
        for r in range(len(state)):
            self._write(self._env(r), state, r)
        self._state = state

    def observation(self) -> np.ndarray:
        return self._state.obs.copy()

    def live(self) -> np.ndarray:
        return ~self._state.done

    def steps(self) -> np.ndarray:
        return self._state.steps.copy()

    def env(self, row: int):
        """The gymnasium env running batch row `row` (read only: a demonstrator reads its MuJoCo data)."""
        return self._envs[row]

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """One env step of joint velocities (n, 9); done rows and rows with active False neither move nor
        count a step."""
        actions = np.asarray(actions, dtype=np.float64)
        s = self._state
        if actions.shape != (len(s), ACT_DIM):
            raise ValueError(f"actions must have shape ({len(s)}, {ACT_DIM}), got {actions.shape}")
        rows = moving_rows(actions, s.done, active, "actions")
        for r in rows:
            env = self._envs[r]
            obs, _, terminated, _, info = env.step(actions[r])
            s.steps[r] += 1
            s.obs[r] = obs["observation"]
            for task in info["step_task_completions"]:
                s.completed_step[r, SUBTASKS.index(task)] = s.steps[r]
            s.done[r] = terminated or s.steps[r] >= self.max_steps
            self._read(env, s, r)
        return StepResult(obs=self.observation(), done=s.done.copy(), success=s.success, steps=s.steps.copy())

    def state(self) -> KitchenState:
        """The current state (not a copy: read only)."""
        return self._state

    def close(self) -> None:
        for env in [*self._envs, *([self._scratch] if self._scratch is not None else [])]:
            env.close()
        self._envs, self._scratch = [], None
