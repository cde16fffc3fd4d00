"""Avoiding demonstrations: D3IL's recorded ones and a scripted demonstrator.

D3IL convention for pairs: a file of T recorded rows (one per 35 ms control step) gives
T - 1 pairs, obs_t = [des_x, des_y, c_x, c_y] at row t and action_t = des_c_pos[t + 1, :2]
- des_c_pos[t, :2]; the last row has no action. Over the 96 files (7,401 rows) this gives
the 7,305 pairs D3IL trains on. Every Demo keeps one more row of positions than it has
pairs: `positions` and `commanded` hold the actual and commanded positions at every row.
"""

from __future__ import annotations

import pickle
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from slfm_cli.core.data import DataError
from slfm_cli.core.safe_pickle import load_numpy_pickle
from tasks.avoiding import L1_Y, L2_Y, L3_Y, MAX_STEPS, N_ROUTES, SUCCESS_Y, AvoidingEnv
from tasks.avoiding_pointmass import START, PointMassPhysics

REQUIRED_KEYS = ("c_pos", "des_c_pos")
FILE_GLOB = "env_*.pkl"




@dataclass(frozen=True, eq=False)
class Demo:
    name: str
    obs: np.ndarray  # (T, 4) [des_x, des_y, c_x, c_y] float64
    actions: np.ndarray  # (T, 2) change of the commanded position
    positions: np.ndarray  # (T + 1, 2) actual positions at every row
    commanded: np.ndarray  # (T + 1, 2) commanded positions at every row
    replay_collided: bool | None = None  # set by resimulation: the replay touched an obstacle

    def __len__(self) -> int:
        return self.obs.shape[0]


def _demo_from_rows(name: str, commanded: np.ndarray, positions: np.ndarray) -> Demo:
    return Demo(
        name=name,
        obs=np.concatenate([commanded[:-1], positions[:-1]], axis=1),
        actions=np.diff(commanded, axis=0),
        positions=positions,
        commanded=commanded,
    )


# Bound on every coordinate of a demonstration (metres): the Avoiding table is well inside it, and
# values beyond it (1e300, say) would overflow the normaliser's spread without being non-finite.
MAX_POSITION_M = 10.0


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else type(exc).__name__


def _load_file(path: Path) -> Demo:
    try:
        content = load_numpy_pickle(path)
    except (EOFError, pickle.UnpicklingError) as err:
        raise DataError(f"{path}: not a readable pickle ({err})") from err
    if not isinstance(content, dict) or not isinstance(content.get("robot"), dict):
        raise DataError(f"{path}: expected a dict with a 'robot' dict")
    robot = content["robot"]
    arrays = {}
    for key in REQUIRED_KEYS:
        if key not in robot:
            raise DataError(f"{path}: missing key 'robot.{key}'")
        try:
            value = np.asarray(robot[key])
        except (ValueError, TypeError) as err:  # ragged nested lists, objects numpy cannot stack
            raise DataError(f"{path}: 'robot.{key}' is not a numeric array ({_first_line(err)})") from None
        if value.ndim != 2 or value.shape[1] != 3 or value.shape[0] < 2:
            raise DataError(f"{path}: 'robot.{key}' must have shape (T >= 2, 3), got {value.shape}")
        if not (np.issubdtype(value.dtype, np.integer) or np.issubdtype(value.dtype, np.floating)):
            raise DataError(f"{path}: 'robot.{key}' has dtype {value.dtype}; real positions in metres expected")
        if not np.isfinite(value).all():
            raise DataError(f"{path}: 'robot.{key}' has non-finite or non-numeric values")
        value = value.astype(np.float64)
        if np.abs(value).max() > MAX_POSITION_M:
            raise DataError(f"{path}: 'robot.{key}' has a position of magnitude {np.abs(value).max():.3g} m; "
                            f"a table-top demonstration stays within {MAX_POSITION_M:g} m")
        arrays[key] = value[:, :2]
    if arrays["c_pos"].shape != arrays["des_c_pos"].shape:
        raise DataError(f"{path}: c_pos and des_c_pos have different lengths")
    return _demo_from_rows(path.stem, arrays["des_c_pos"], arrays["c_pos"])


def load_avoiding_demos(data_dir, resimulate: bool = False) -> list[Demo]:
    """All env_*.pkl demonstrations in data_dir, sorted by file name.

    resimulate replaces the actual-position channel by replaying the commanded positions
    through PointMassPhysics; each Demo's replay_collided then says whether its replay
    touched an obstacle (the replay runs on through contacts to cover the whole demo).
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataError(f"data directory not found: {data_dir}")
    files = sorted(data_dir.glob(FILE_GLOB))
    if not files:
        raise DataError(f"no {FILE_GLOB} files in {data_dir}")
    demos = [_load_file(path) for path in files]
    return resimulate_demos(demos) if resimulate else demos


def resimulate_demos(demos: Sequence[Demo], physics: PointMassPhysics | None = None) -> list[Demo]:
    """Replay every demo's commanded positions from rest at its first actual position, batched."""
    physics = physics if physics is not None else PointMassPhysics()
    rows = np.array([len(d.commanded) for d in demos])
    longest = int(rows.max())
    # Finished demos keep receiving their last command; their extra rows are cut off below.
    commanded = np.stack(
        [np.pad(d.commanded, ((0, longest - len(d.commanded)), (0, 0)), mode="edge") for d in demos]
    )
    states = physics.initial_states(len(demos), np.stack([d.positions[0] for d in demos]))
    positions = np.empty_like(commanded)
    positions[:, 0] = physics.positions(states)
    collided = np.zeros(len(demos), dtype=bool)
    for t in range(1, longest):
        out = physics.step(states, commanded[:, t])
        states, contact = out.states, out.contact
        positions[:, t] = physics.positions(states)
        collided |= contact & (t < rows)
    return [
        replace(
            _demo_from_rows(d.name, d.commanded, positions[i, : rows[i]].copy()),
            replay_collided=bool(collided[i]),
        )
        for i, d in enumerate(demos)
    ]


# Scripted demonstrator: gap centres per level (x), chosen with >= 3 cm clearance from both
# neighbouring obstacles for the rod, and the largest lateral offset drawn around them.
GAP_CENTRES = (
    np.array([0.43, 0.57]),
    np.array([0.36, 0.50, 0.64]),
    np.array([0.28, 0.425, 0.575, 0.72]),
)
GAP_OFFSET = (0.02, 0.012, 0.012)
PATH_END_Y = 0.45
SPEED_RANGE = (0.011, 0.015)  # m per control step, matching the recorded commanded speeds


def route_digits(route_index: int) -> tuple[int, int, int]:
    """Route number 0..23 -> (L1, L2, L3) digits."""
    return route_index // 12, (route_index // 4) % 3, route_index % 4


def _smoothstep(u: np.ndarray) -> np.ndarray:
    return u * u * (3.0 - 2.0 * u)


def scripted_commands(route_index: int, rng: np.random.Generator) -> np.ndarray:
    """Commanded positions (MAX_STEPS + 1, 2) for one demo along the given route.

    The path is x(y) through the chosen gaps, level with the obstacle rows (so the rod
    crosses each row straight) and blending between rows with a smoothstep; it is then
    timed by arc length with a human-like speed profile: a short pause, a ramp up, a
    slowly varying cruise speed and small per-step jitter.
    """
    digits = route_digits(route_index)
    rows_y = np.array([START[1], L1_Y, L2_Y, L3_Y, PATH_END_Y])
    rows_x = [START[0]]
    for level, digit in enumerate(digits):
        rows_x.append(GAP_CENTRES[level][digit] + rng.uniform(-1, 1) * GAP_OFFSET[level])
    rows_x.append(rows_x[-1] + rng.uniform(-0.03, 0.03))
    y = np.linspace(rows_y[0], rows_y[-1], 2000)
    segment = np.clip(np.searchsorted(rows_y, y, side="right") - 1, 0, len(rows_y) - 2)
    u = (y - rows_y[segment]) / (rows_y[segment + 1] - rows_y[segment])
    x = np.array(rows_x)[segment] + np.diff(rows_x)[segment] * _smoothstep(u)
    path = np.stack([x, y], axis=1)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])

    steps = np.arange(MAX_STEPS)
    pause = rng.integers(0, 10)
    ramp = rng.uniform(3.0, 7.0)
    cruise = rng.uniform(*SPEED_RANGE)
    wobble = 1.0 + 0.15 * np.sin(2 * np.pi * (steps / rng.uniform(25, 60) + rng.uniform()))
    speed = cruise * wobble * np.clip((steps - pause + 1) / ramp, 0.0, 1.0)
    distance = np.concatenate([[0.0], np.cumsum(speed)])
    commanded = np.stack([np.interp(distance, arc, path[:, 0]), np.interp(distance, arc, path[:, 1])], axis=1)
    jitter = rng.normal(0.0, 0.0004, commanded.shape) * (distance > 0)[:, None]
    return commanded + jitter


def scripted_demos(n: int, seed: int, max_rounds: int = 20) -> list[Demo]:
    """n scripted demos, demo i on route i % 24, each succeeding without contact.

    All candidates of a round run together in one AvoidingEnv; a demo that collides or
    times out is redrawn from the next attempt's generator, so results depend on seed only.
    """
    routes = np.arange(n) % N_ROUTES
    accepted: dict[int, Demo] = {}
    physics = PointMassPhysics()
    try:
        for attempt in range(max_rounds):
            _run_scripted_round(routes, accepted, physics, seed, attempt)
    finally:
        physics.close()
    if len(accepted) < n:
        raise RuntimeError(f"scripted demonstrator: {n - len(accepted)} demos failed {max_rounds} attempts")
    return [accepted[i] for i in range(n)]


def _run_scripted_round(
    routes: np.ndarray, accepted: dict[int, Demo], physics: PointMassPhysics, seed: int, attempt: int
) -> None:
    """Run one batch of candidates for the demos not yet accepted; adds the good ones to accepted."""
    pending = [i for i in range(len(routes)) if i not in accepted]
    if not pending:
        return
    commanded = np.stack(
        [scripted_commands(int(routes[i]), np.random.default_rng([seed, i, attempt])) for i in pending]
    )
    env = AvoidingEnv(len(pending), physics)
    positions = [env.positions()]
    commands = [env.commanded()]
    for t in range(MAX_STEPS):
        # Envs already done ignore their actions, so every row can follow its own script.
        result = env.step(commanded[:, t + 1] - env.commanded())
        positions.append(env.positions())
        commands.append(env.commanded())
        if result.done.all():
            break
    positions, commands = np.stack(positions, axis=1), np.stack(commands, axis=1)
    good = result.success & ~result.collision
    for k, i in enumerate(pending):
        if good[k]:
            rows = int(result.steps[k]) + 1
            route = "".join(map(str, route_digits(int(routes[i]))))
            accepted[i] = _demo_from_rows(
                f"scripted_{seed}_{i:04d}_route{route}", commands[k, :rows].copy(), positions[k, :rows].copy()
            )


def demo_statistics(demos: Sequence[Demo]) -> dict[str, float]:
    """Summary numbers for comparing demonstration sets."""
    lengths = np.array([len(d) for d in demos])
    step = np.concatenate([np.linalg.norm(d.actions, axis=1) for d in demos])
    moving = step[step > 1e-6]
    return {
        "n_demos": len(demos),
        "n_pairs": int(lengths.sum()),
        "length_mean": float(lengths.mean()),
        "length_min": int(lengths.min()),
        "length_max": int(lengths.max()),
        "step_norm_mean": float(step.mean()),
        "moving_step_norm_mean": float(moving.mean()),
        "moving_step_norm_p95": float(np.percentile(moving, 95)),
        "steps_to_success_mean": float(np.mean([np.argmax(d.positions[:, 1] > SUCCESS_Y) for d in demos])),
        "x_range_min": float(min(d.positions[:, 0].min() for d in demos)),
        "x_range_max": float(max(d.positions[:, 0].max() for d in demos)),
    }
