"""The scripted demonstrator of Forks and the LeRobotDataset it writes.

Demo i resets with seed i and takes gap FORKS[i % 3]: a proportional controller (gain GAIN, clipped to the
action box) through two waypoints below and above its gap, then to the goal, the waypoints' x jittered by
JITTER (a named slfm stream keyed by the demo). Its actions are rounded to float32 before they are applied,
so the dataset (float32, as LeRobot stores states and actions) replays exactly.

The dataset is LeRobotDataset v3.0's layout: `meta/info.json` (codebase_version, fps, features),
`meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet` (per episode: length and frame range) and
the frames in `data/chunk-000/file-000.parquet` (observation.state, action, timestamp, frame_index,
episode_index, index, task_index). `python -m slfm_forks.demos FOLDER` writes it; the package ships the
one `dataset_folder()` names.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from .env import DT, GAPS, GOAL, WALL_Y_HIGH, WALL_Y_LOW, ForksEnv

FORKS = tuple(GAPS)
N_DEMOS = 30
SEED = 0
GAIN = 4.0
JITTER = 0.02
WAYPOINT_RADIUS = 0.04
TASK = "cross the wall through a gap and reach the goal"


def dataset_folder() -> Path:
    """The dataset this package ships (written by `write_dataset(dataset_folder())`)."""
    return Path(__file__).resolve().parent / "data" / "forks-v0"


def demo(index: int, seed: int = SEED) -> tuple[np.ndarray, np.ndarray]:
    """(observations (T + 1, 4), actions (T, 2)) of demo `index` through gap FORKS[index % 3]."""
    from slfm_cli.core import rng

    gap = GAPS[FORKS[index % len(FORKS)]]
    jitter = JITTER * rng.normal(seed, index, 0, "forks/demo/waypoints", 2)[0]
    waypoints = [np.array([gap + jitter[0], WALL_Y_LOW - 0.1]), np.array([gap + jitter[1], WALL_Y_HIGH + 0.1]), GOAL]
    env = ForksEnv()
    obs, _ = env.reset(seed=index)
    observations, actions, k = [obs], [], 0
    for _ in range(200):
        if k < 2 and np.linalg.norm(obs[:2] - waypoints[k]) < WAYPOINT_RADIUS:
            k += 1
        action = np.clip(GAIN * (waypoints[k] - obs[:2]), -1.0, 1.0).astype(np.float32).astype(np.float64)
        obs, _, terminated, _, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        if terminated:
            break
    else:
        raise RuntimeError(f"Forks demo {index} did not reach the goal")
    return np.asarray(observations), np.asarray(actions)


def write_dataset(folder: Path, n_demos: int = N_DEMOS, seed: int = SEED) -> Path:
    """Write demos 0..n-1 as a LeRobotDataset v3.0 into folder (which must not exist yet)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder = Path(folder)
    folder.mkdir(parents=True)
    states, actions, episode, frame = [], [], [], []
    for i in range(n_demos):
        obs, act = demo(i, seed)
        states.append(obs[:-1])  # a frame is a state and the action taken in it
        actions.append(act)
        episode.append(np.full(len(act), i))
        frame.append(np.arange(len(act)))
    states, actions = np.concatenate(states).astype(np.float32), np.concatenate(actions).astype(np.float32)
    episode, frame = np.concatenate(episode), np.concatenate(frame)
    n = len(frame)
    vector = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])  # noqa: E731
    frames = pa.table({"observation.state": vector(states), "action": vector(actions),
                       "timestamp": pa.array((frame * DT).astype(np.float32)), "frame_index": pa.array(frame),
                       "episode_index": pa.array(episode), "index": pa.array(np.arange(n)),
                       "task_index": pa.array(np.zeros(n, dtype=np.int64))})
    (folder / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(frames, folder / "data" / "chunk-000" / "file-000.parquet")
    lengths = np.bincount(episode)
    ends = np.cumsum(lengths)
    (folder / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"episode_index": pa.array(np.arange(n_demos)),
                             "tasks": pa.array([[TASK]] * n_demos), "length": pa.array(lengths),
                             "data/chunk_index": pa.array(np.zeros(n_demos, dtype=np.int64)),
                             "data/file_index": pa.array(np.zeros(n_demos, dtype=np.int64)),
                             "dataset_from_index": pa.array(ends - lengths), "dataset_to_index": pa.array(ends)}),
                   folder / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0]), "task": pa.array([TASK])}), folder / "meta" / "tasks.parquet")
    scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
    info = {"codebase_version": "v3.0", "robot_type": "point", "total_episodes": n_demos, "total_frames": n,
            "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": round(1 / DT), "splits": {"train": f"0:{n_demos}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": {"observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "vx", "vy"]},
                         "action": {"dtype": "float32", "shape": [2], "names": ["vx_command", "vy_command"]},
                         "timestamp": scalar("float32"), "frame_index": scalar("int64"),
                         "episode_index": scalar("int64"), "index": scalar("int64"), "task_index": scalar("int64")}}
    (folder / "meta" / "info.json").write_text(json.dumps(info, indent=2) + "\n")
    return folder


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m slfm_forks.demos FOLDER")
    print(write_dataset(Path(sys.argv[1])))
