"""PushT demonstrations: Diffusion Policy's human ones (zarr) and a scripted pusher.

The store (`pusht/pusht_cchi_v7_replay.zarr` under the data root) holds per frame
`data/state` (agent x, y, block x, y, block angle), `data/action` (the agent target),
`data/keypoint` (9 block keypoints) and `meta/episode_ends`; episode i was recorded from the
reset with seed i. A frame's observation is [keypoints (18), agent x, y] and its action the
target sent at that frame, as Diffusion Policy's low-dim PushT dataset builds them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slfm_cli.core.data import DataError
from tasks.data_root import resolve_data_root

STORE = Path("pusht") / "pusht_cchi_v7_replay.zarr"
ARRAYS = {"data/state": (5,), "data/action": (2,), "data/keypoint": (9, 2)}


@dataclass(frozen=True, eq=False)
class PushTDemo:
    reset_seed: int
    obs: np.ndarray  # (T, 20)
    actions: np.ndarray  # (T, 2) absolute agent targets
    states: np.ndarray  # (T, 5) agent x, y, block x, y, angle at every frame

    def __len__(self) -> int:
        return self.obs.shape[0]


def pusht_store(data_root=None) -> Path:
    return resolve_data_root(data_root) / STORE


def _read(root, name: str, path: Path) -> np.ndarray:
    try:
        node = root[name]
    except KeyError:
        raise DataError(f"{path} lacks the array '{name}' (not a Diffusion Policy PushT store)") from None
    try:
        return np.asarray(node[...])
    except Exception as exc:  # noqa: BLE001 - a damaged chunk can raise anything from the codec
        raise DataError(f"{path}: cannot read '{name}' ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})"
                        ) from None


def load_pusht_demos(path: Path | None = None) -> list[PushTDemo]:
    """The episodes of a PushT zarr store, validated: every array present, lengths consistent,
    values finite, episode ends strictly increasing up to the frame count."""
    import zarr

    path = Path(path) if path is not None else pusht_store()
    if not path.is_dir():
        raise DataError(f"PushT data not found at {path} (give --data ROOT holding {STORE}, or use "
                        "--set data.source=scripted)")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:  # noqa: BLE001 - zarr raises several types for a non-store folder
        raise DataError(f"{path} is not a readable zarr store ({type(exc).__name__})") from None
    arrays = {name: _read(root, name, path) for name in ARRAYS}
    ends = _read(root, "meta/episode_ends", path)
    n = arrays["data/state"].shape[0]
    for name, tail in ARRAYS.items():
        a = arrays[name]
        if a.ndim != 1 + len(tail) or a.shape[1:] != tail or a.shape[0] != n:
            raise DataError(f"{path}: '{name}' has shape {a.shape}, expected ({n}, {', '.join(map(str, tail))})")
        if not np.issubdtype(a.dtype, np.floating) or not np.isfinite(a).all():
            raise DataError(f"{path}: '{name}' holds non-finite or non-float values")
    if ends.ndim != 1 or not np.issubdtype(ends.dtype, np.integer) or len(ends) == 0:
        raise DataError(f"{path}: 'meta/episode_ends' must be a non-empty 1-d integer array")
    if ends[0] <= 0 or (np.diff(ends) <= 0).any() or ends[-1] != n:
        raise DataError(f"{path}: 'meta/episode_ends' must increase strictly and end at the frame count {n} "
                        f"(ends at {int(ends[-1])})")
    state, action, kp = (arrays[k].astype(np.float64) for k in ARRAYS)
    starts = np.concatenate([[0], ends[:-1]])
    return [PushTDemo(reset_seed=i, obs=np.concatenate([kp[a:b].reshape(b - a, -1), state[a:b, :2]], axis=1),
                      actions=action[a:b], states=state[a:b])
            for i, (a, b) in enumerate(zip(starts, ends, strict=True))]


def scripted_pusht_demos(n: int, seed: int, steps: int = 80) -> list[PushTDemo]:
    """n episodes of a scripted pusher on the simulator (for tests and the demo without data).

    From the reset of seed 10_000 * (seed + 1) + i the agent heads for a point 70 px behind the
    block (seen from the goal), then pushes the block toward the goal; the commanded target
    moves at most 12 px per step."""
    from tasks.pusht import PushTEnv

    goal = np.array([256.0, 256.0])
    env = PushTEnv(first_seed=10_000 * (seed + 1), max_steps=steps)
    env.restore(env.initial_state(np.arange(n)))
    obs, acts, poses = [env.observation()], [], []
    for _ in range(steps):
        s = env.state()
        poses.append(np.concatenate([s.agent, s.block], axis=1))
        away = s.block[:, :2] - goal
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
        behind = s.block[:, :2] + 70.0 * away
        gap = behind - s.agent
        far = np.linalg.norm(gap, axis=1) > 20.0
        heading = np.where(far[:, None], gap, -away)
        heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
        target = np.clip(s.agent + 12.0 * heading, 20.0, 492.0)
        acts.append(target)
        obs.append(env.step(target).obs)
    final = env.state()  # an episode that succeeded early ends at its last applied step
    obs_arr, act_arr, pose_arr = (np.stack(x, axis=1) for x in (obs[:-1], acts, poses))
    return [PushTDemo(reset_seed=int(final.reset_seed[i]), obs=obs_arr[i, :t], actions=act_arr[i, :t],
                      states=pose_arr[i, :t]) for i, t in enumerate(final.steps)]
