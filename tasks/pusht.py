"""PushT on the field's own simulation (the `gym-pusht` package, pymunk), batched.

Physics: every episode is one `gym_pusht` PushTEnv (obs_type "state"): a kinematic disc of
radius 15 driven by a PD law (k_p 100, k_v 20) toward the commanded target for 10 pymunk steps
of 0.01 s per env step (10 Hz), pushing a T block (mass 1) toward the goal pose (256, 256, pi/4)
in a 512 x 512 walled arena. Reset with seed s draws the start state as Diffusion Policy's
PushT does (episode i of the human data was recorded from seed i), so the recorded episodes
replay (tests/test_pusht.py). pymunk < 7 is pinned because gym-pusht registers its contact
counter with `Space.add_collision_handler`, which pymunk 7 removed.

Observation (20 numbers, Diffusion Policy's low-dim PushT benchmark): the 9 block keypoints
(x0, y0, ..., x8, y8, pixels) followed by the agent position. The keypoints are fixed points
of the block frame (BLOCK_KEYPOINTS, recovered from the recorded keypoints: world =
R(angle) local + position); DP derived them by farthest-point sampling on the rendered T.
Action: the agent's absolute target position (pixels).

Metric (as Diffusion Policy reports it): reward_t = min(coverage_t / 0.95, 1), coverage the
fraction of the goal T's area the block covers; an episode's score is its maximum reward over
at most 300 env steps; success = coverage > 0.95, which ends the episode (its score is then 1).
The coverage is gym-pusht's quantity computed reproducibly here (`coverage`, see there).
Test episodes e = 0, 1, ... reset with seed TEST_SEED + e (DP's test seeds 100000-100049).

Contact strategy (the intervention labels): the side of the T the agent first touches, judged
after every env step in the block frame: the agent's centre is within AGENT_RADIUS +
CONTACT_MARGIN of the T outline, and the nearest outline edge names the side: `cap` (the bar's
straight face, local y = 0), `foot` (the stem's end, y = 120), `left` (the faces with local
x < 0: the bar's left end and underside, the stem's left face) or `right` (their mirror); and
the side it touched for the most env steps (`main_side`).

Snapshot/restore: pymunk keeps contact impulses between steps (warm starting) that its API
neither reads nor writes, so bodies' positions and velocities alone do not continue a run bit
for bit (measured: 22 px apart within 100 steps). A state row therefore holds the reset seed
and the commanded targets applied so far; restore rebuilds a simulator by replaying them
(pymunk is deterministic), and reuses the live simulator when it is the row's own.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass

import numpy as np

from slfm_cli.core.task_contract import BatchState, moving_rows

MAX_STEPS = 300
TEST_SEED = 100_000  # Diffusion Policy's first PushT test seed
SUCCESS_COVERAGE = 0.95
AGENT_RADIUS = 15.0
CONTACT_MARGIN = 1.0  # pixels: an env step samples the contact only at its end
OBS_DIM = 20
POSITION = slice(18, 20)  # the agent position inside an observation frame
# (9, 2) block-frame keypoints (pixels); the median over the 25,650 recorded frames, whose
# keypoints they reproduce to 1.5e-5 px (median) and 0.04 px (99th percentile)
BLOCK_KEYPOINTS = np.array([
    [9.2695, 90.0411], [-60.9833, -1.1870], [60.9129, -1.3930], [-0.2705, 25.5437], [-14.0653, 122.8158],
    [39.0027, 32.8576], [-39.9664, 32.7295], [-16.8245, 62.8632], [23.5416, -1.7001]])
# The T's outline in the block frame (gym-pusht's add_tee, scale 30), counter-clockwise edges
T_OUTLINE = np.array([[-60, 0], [60, 0], [60, 30], [15, 30], [15, 120], [-15, 120], [-15, 30], [-60, 30]],
                     dtype=np.float64)
SIDES = ("cap", "right", "foot", "left")
_EDGE_SIDE = np.array([0, 1, 1, 1, 2, 3, 3, 3])  # outline edge -> index into SIDES
NO_CONTACT = -1


GOAL_POSE = (256.0, 256.0, math.pi / 4)  # gym-pusht's goal: x, y, angle
# The T as gym-pusht builds it: two rectangles (block frame) that share the edge y = 30
T_RECTANGLES = (np.array([[-60.0, 30.0], [60.0, 30.0], [60.0, 0.0], [-60.0, 0.0]]),
                np.array([[-15.0, 30.0], [-15.0, 120.0], [15.0, 120.0], [15.0, 30.0]]))
T_AREA = 120.0 * 30.0 + 30.0 * 90.0


def _polygon_area(points: list[tuple[float, float]]) -> float:
    """Shoelace area of a polygon (vertices in order), positive for counter-clockwise."""
    n = len(points)
    return 0.5 * math.fsum(points[i][0] * points[(i + 1) % n][1] - points[(i + 1) % n][0] * points[i][1]
                           for i in range(n))


def _clip(subject: list[tuple[float, float]], clipper: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Sutherland-Hodgman: the part of a polygon inside a convex counter-clockwise polygon."""
    out = subject
    for i in range(len(clipper)):
        (ax, ay), (bx, by) = clipper[i], clipper[(i + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break
        side = [(bx - ax) * (py - ay) - (by - ay) * (px - ax) for px, py in inp]
        for j in range(len(inp)):
            p, q, sp, sq = inp[j], inp[(j + 1) % len(inp)], side[j], side[(j + 1) % len(inp)]
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _world_rectangles(x: float, y: float, angle: float) -> list[list[tuple[float, float]]]:
    c, s = math.cos(angle), math.sin(angle)
    rects = []
    for rect in T_RECTANGLES:
        pts = [(x + c * px - s * py, y + s * px + c * py) for px, py in rect]
        rects.append(pts if _polygon_area(pts) > 0 else pts[::-1])
    return rects


def coverage(block: np.ndarray) -> float:
    """Fraction of the goal T's area the block at pose (x, y, angle) covers.

    gym-pusht computes the same quantity with shapely, whose overlay is not reproducible in the
    last bit (measured: the max coverage of an episode changed by 1-2 ulp between identical runs);
    the T is two convex rectangles, so the area is a sum of four convex clips, computed here in a
    fixed order of float operations (agrees with shapely to 1e-12)."""
    goal = _world_rectangles(*GOAL_POSE)
    blocks = _world_rectangles(float(block[0]), float(block[1]), float(block[2]))
    area = math.fsum(_polygon_area(_clip(b, g)) if b else 0.0 for b in blocks for g in goal)
    return area / T_AREA


def keypoints(block_xy: np.ndarray, block_angle: np.ndarray) -> np.ndarray:
    """(n, 9, 2) world keypoints of blocks at positions (n, 2) and angles (n,)."""
    c, s = np.cos(block_angle)[:, None], np.sin(block_angle)[:, None]
    lx, ly = BLOCK_KEYPOINTS[None, :, 0], BLOCK_KEYPOINTS[None, :, 1]
    return np.stack([c * lx - s * ly + block_xy[:, :1], s * lx + c * ly + block_xy[:, 1:2]], axis=-1)


def block_pose(frames: np.ndarray) -> np.ndarray:
    """(n, 3) block x, y, angle from observation frames (n, 20): the rigid fit of BLOCK_KEYPOINTS
    to the frame's 9 keypoints (2-d Procrustes; exact for keypoints made by `keypoints`)."""
    world = frames[:, :18].reshape(-1, 9, 2)
    local_mean = BLOCK_KEYPOINTS.mean(0)
    w = world - world.mean(1, keepdims=True)
    v = BLOCK_KEYPOINTS - local_mean
    cross = (v[None, :, 0] * w[..., 1] - v[None, :, 1] * w[..., 0]).sum(1)
    dot = (v[None, :, 0] * w[..., 0] + v[None, :, 1] * w[..., 1]).sum(1)
    angle = np.arctan2(cross, dot)
    c, s = np.cos(angle), np.sin(angle)
    rotated_mean = np.stack([c * local_mean[0] - s * local_mean[1], s * local_mean[0] + c * local_mean[1]], 1)
    return np.concatenate([world.mean(1) - rotated_mean, angle[:, None]], axis=1)


def observation(agent_xy: np.ndarray, block_xy: np.ndarray, block_angle: np.ndarray) -> np.ndarray:
    """(n, 20) observation frames: 9 keypoints then the agent position."""
    return np.concatenate([keypoints(block_xy, block_angle).reshape(len(agent_xy), -1), agent_xy], axis=1)


def to_block_frame(points: np.ndarray, block_xy: np.ndarray, block_angle: np.ndarray) -> np.ndarray:
    """(n, 2) world points in each block's frame."""
    d = points - block_xy
    c, s = np.cos(block_angle), np.sin(block_angle)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def outline_distance(local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance to the T outline, nearest edge) of block-frame points (n, 2)."""
    a, b = T_OUTLINE, np.roll(T_OUTLINE, -1, axis=0)
    ab = b - a
    t = np.clip(((local[:, None, :] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    nearest = a + t[..., None] * ab
    dist = np.linalg.norm(local[:, None, :] - nearest, axis=-1)
    edge = dist.argmin(1)
    return dist[np.arange(len(local)), edge], edge


def contact_side(agent_xy: np.ndarray, block_xy: np.ndarray, block_angle: np.ndarray) -> np.ndarray:
    """(n,) index into SIDES of the face each agent touches, NO_CONTACT where it touches none."""
    dist, edge = outline_distance(to_block_frame(agent_xy, block_xy, block_angle))
    return np.where(dist <= AGENT_RADIUS + CONTACT_MARGIN, _EDGE_SIDE[edge], NO_CONTACT)


def side_name(index: int) -> str:
    return "none" if index < 0 else SIDES[int(index)]


def main_side(contact_steps: np.ndarray) -> np.ndarray:
    """(n,) the side each agent touched for the most env steps (ties: the first in SIDES),
    NO_CONTACT where it never touched: the pushing strategy, beside the first side touched."""
    return np.where(contact_steps.sum(1) > 0, contact_steps.argmax(1), NO_CONTACT)


def make_simulator():
    """One gym-pusht PushTEnv (state observations, nothing rendered)."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame prints a banner on import
    from gym_pusht.envs.pusht import PushTEnv as GymPushT

    return GymPushT(obs_type="state", render_mode="rgb_array")


def simulator_version() -> str:
    from importlib.metadata import version

    return f"gym-pusht {version('gym-pusht')}, pymunk {version('pymunk')}"


@dataclass
class PushTState(BatchState):
    """Everything needed to continue a batch of PushT episodes bit for bit; axis 0 is the batch."""

    reset_seed: np.ndarray  # (n,) int64
    targets: np.ndarray  # (n, MAX_STEPS, 2) float64, commanded targets applied so far
    steps: np.ndarray  # (n,) int64
    agent: np.ndarray  # (n, 2) agent position
    block: np.ndarray  # (n, 3) block x, y, angle
    coverage: np.ndarray  # (n,) coverage after the last step
    score: np.ndarray  # (n,) max over steps of min(coverage / 0.95, 1)
    done: np.ndarray  # (n,) bool
    success: np.ndarray  # (n,) bool
    first_contact_step: np.ndarray  # (n,) int64, env step of the first contact, -1 = none yet
    first_contact_side: np.ndarray  # (n,) int64, index into SIDES, NO_CONTACT = none yet
    contact_steps: np.ndarray  # (n, 4) int64, env steps ending in contact with each side
    sim_id: np.ndarray  # (n,) int64, the simulator that held this row when it was taken



@dataclass(frozen=True)
class StepResult:
    obs: np.ndarray  # (n, 20)
    done: np.ndarray
    success: np.ndarray
    steps: np.ndarray


_SIM_IDS = itertools.count()  # process-wide, so a row's id names one simulator and its history


class PushTEnv:
    """A batch of PushT episodes advanced together; finished episodes stay frozen.

    Each row's simulator lives in a pool keyed by the row's sim_id; a simulator only moves
    forward, so (sim_id, steps) names one history and restore reuses a simulator exactly when
    both match (otherwise it replays the row's targets from reset)."""

    POSITION = POSITION

    def __init__(self, first_seed: int = TEST_SEED, max_steps: int = MAX_STEPS):
        if not 1 <= max_steps <= MAX_STEPS:
            raise ValueError(f"max_steps must lie in [1, {MAX_STEPS}]")
        self.first_seed, self.max_steps = int(first_seed), int(max_steps)
        self.name = "gym-pusht"
        self._pool: dict[int, object] = {}
        self._state = self.initial_state(np.zeros(0, dtype=np.int64))
        self.replayed_steps = 0  # env steps spent rebuilding simulators (restore cost)

    # -- states ---------------------------------------------------------------------------
    def initial_state(self, episodes) -> PushTState:
        """Fresh episodes; episode e resets with seed first_seed + e."""
        seeds = self.first_seed + np.asarray(episodes, dtype=np.int64)
        n = len(seeds)
        state = PushTState(reset_seed=seeds, targets=np.zeros((n, MAX_STEPS, 2)),
                           steps=np.zeros(n, dtype=np.int64), agent=np.zeros((n, 2)), block=np.zeros((n, 3)),
                           coverage=np.zeros(n), score=np.zeros(n), done=np.zeros(n, dtype=bool),
                           success=np.zeros(n, dtype=bool), first_contact_step=np.full(n, -1, dtype=np.int64),
                           first_contact_side=np.full(n, NO_CONTACT, dtype=np.int64),
                           contact_steps=np.zeros((n, len(SIDES)), dtype=np.int64),
                           sim_id=np.full(n, -1, dtype=np.int64))
        for r in range(n):
            sim = make_simulator()
            sim.reset(seed=int(seeds[r]))
            sim._slfm_steps = 0
            state.sim_id[r] = sid = next(_SIM_IDS)
            self._pool[sid] = sim  # claimed by the restore that starts these episodes
            state.agent[r], state.block[r] = self._pose(sim)
            state.coverage[r] = coverage(state.block[r])
            state.score[r] = min(state.coverage[r] / SUCCESS_COVERAGE, 1.0)
        side = contact_side(state.agent, state.block[:, :2], state.block[:, 2])
        state.first_contact_step[side >= 0] = 0
        state.first_contact_side[:] = side
        return state

    @staticmethod
    def _pose(sim) -> tuple[np.ndarray, np.ndarray]:
        a, b = sim.agent.position, sim.block.position
        return np.array([a[0], a[1]]), np.array([b[0], b[1], sim.block.angle])

    def snapshot(self) -> PushTState:
        return self._state.copy()

    def restore(self, state: PushTState) -> None:
        state = state.copy()
        pool: dict[int, object] = {}
        for r in range(len(state)):
            sid = int(state.sim_id[r])
            sim = self._pool.get(sid)
            if sim is not None and sid not in pool and getattr(sim, "_slfm_steps", -1) == state.steps[r]:
                pool[sid] = sim
                continue
            sim = make_simulator()
            sim.reset(seed=int(state.reset_seed[r]))
            for t in range(int(state.steps[r])):
                sim.step(state.targets[r, t])
            self.replayed_steps += int(state.steps[r])
            sim._slfm_steps = int(state.steps[r])
            sid = next(_SIM_IDS)
            state.sim_id[r] = sid
            pool[sid] = sim
        self._pool, self._state = pool, state

    # -- queries --------------------------------------------------------------------------
    @property
    def n_envs(self) -> int:
        return len(self._state)

    def observation(self) -> np.ndarray:
        s = self._state
        return observation(s.agent, s.block[:, :2], s.block[:, 2])

    def live(self) -> np.ndarray:
        return ~self._state.done

    def steps(self) -> np.ndarray:
        return self._state.steps.copy()

    # -- dynamics -------------------------------------------------------------------------
    def step(self, targets: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """One env step toward absolute agent targets (n, 2); done rows and rows with active
        False neither move nor count a step."""
        targets = np.asarray(targets, dtype=np.float64)
        s = self._state
        if targets.shape != (len(s), 2):
            raise ValueError(f"targets must have shape ({len(s)}, 2), got {targets.shape}")
        rows = moving_rows(targets, s.done, active, "targets")
        for r in rows:
            sim = self._pool[int(s.sim_id[r])]
            sim.step(targets[r])
            sim._slfm_steps += 1
            s.targets[r, s.steps[r]] = targets[r]
            s.steps[r] += 1
            s.agent[r], s.block[r] = self._pose(sim)
            s.coverage[r] = coverage(s.block[r])  # gym-pusht's reward and termination, reproducibly
            s.score[r] = max(s.score[r], min(s.coverage[r] / SUCCESS_COVERAGE, 1.0))
            s.success[r] = s.coverage[r] > SUCCESS_COVERAGE
        if len(rows):
            side = contact_side(s.agent[rows], s.block[rows, :2], s.block[rows, 2])
            first = (s.first_contact_side[rows] == NO_CONTACT) & (side >= 0)
            s.first_contact_side[rows[first]] = side[first]
            s.first_contact_step[rows[first]] = s.steps[rows[first]]
            touching = side >= 0
            s.contact_steps[rows[touching], side[touching]] += 1
            s.done[rows] = s.success[rows] | (s.steps[rows] >= self.max_steps)
        return StepResult(obs=self.observation(), done=s.done.copy(), success=s.success.copy(),
                          steps=s.steps.copy())

    def state(self) -> PushTState:
        """The current state (not a copy: read only)."""
        return self._state

    def close(self) -> None:
        """Drop the simulators (gym-pusht's own close shuts pygame down for every simulator of the process)."""
        self._pool = {}
