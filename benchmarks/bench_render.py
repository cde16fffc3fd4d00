"""Rendering speed: frames per second of each scene, and the time of a 6-panel branch-style video.

    python -m benchmarks.bench_render [--data ROOT] [--frames 40]

Per scene (d3il's Panda through MuJoCo offscreen, gym-pusht's drawing, the 2-D fallback) and per
size (320x240, 640x480): frames per second of drawing a state with its trail, medians of 3 runs.
Then the goal case: six panels of about 80 steps each (real d3il states, replayed from the committed
FM paper-preset episodes of results/avoiding-d3il-paper/) drawn, composed and written as MP4 + GIF,
end to end. Timing goes to stdout; nothing is written under the repository.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from tasks.scenes import choose_gl_backend

choose_gl_backend()  # before mujoco is imported

SIZES = ((320, 240), (640, 480))
REPO = Path(__file__).resolve().parents[1]
TABLES = REPO / "results" / "avoiding-d3il-paper"


def _fps(draw, states, trail) -> float:
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        for i, s in enumerate(states):
            draw(s, trail[: i + 1], np.zeros(i + 1, dtype=np.int64))
        runs.append(len(states) / (time.perf_counter() - t0))
    return statistics.median(runs)


def d3il_states(data, n_episodes: int = 6, max_steps: int = 80):
    from protocols.render import episode_track
    from slfm_cli.core.tables import read_table
    from tasks.avoiding import make_physics
    from tasks.avoiding_task import AvoidingTask

    steps, meta = read_table(TABLES / "avoiding_steps-fm-s1.parquet")
    episodes, _ = read_table(TABLES / "avoiding_episodes-fm-s1.parquet")
    physics = make_physics("d3il", float(meta["l3_radius"]), data)
    task = AvoidingTask()
    sim = task.on_physics(physics).make()
    tracks = []
    for row in episodes.sort_values("steps", ascending=False).head(n_episodes).itertuples():
        track = episode_track(task, sim, steps[steps.episode == row.episode], row,
                              int(meta["config"]["data"]["execute_steps"]))
        track.states, track.xy, track.colours = (track.states[: max_steps + 1], track.xy[: max_steps + 1],
                                                 track.colours[: max_steps + 1])
        tracks.append(track)
    return physics, tracks


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    from protocols.render import Clip, render_clip, scene_drawer
    from protocols.video import write_gif, write_mp4

    physics, tracks = d3il_states(args.data)
    d3il = tracks[0]
    n = min(args.frames, d3il.length)
    pusht_poses = [np.r_[200.0 + i, 150.0 + 0.5 * i, 256.0, 300.0, 0.01 * i] for i in range(n)]
    print("| scene | 320x240 | 640x480 |\n|---|---|---|")
    for label, task, scene_physics, states, trail, links in (
            ("d3il, top camera (arm links hidden)", "avoiding", physics, d3il.states[:n], d3il.xy, False),
            ("d3il, top camera with the arm's links", "avoiding", physics, d3il.states[:n], d3il.xy, True),
            ("d3il, D3IL's bp_cam", "avoiding", physics, d3il.states[:n], d3il.xy, None),
            ("PushT (gym-pusht drawing)", "pusht", None, pusht_poses, np.array([p[:2] for p in pusht_poses]), None),
            ("2-D top-down (matplotlib)", "avoiding", None, d3il.states[:n], d3il.xy, None)):
        cells = []
        for w, h in SIZES:
            camera = "bp_cam" if "bp_cam" in label else "top"
            draw, close = scene_drawer(task, scene_physics if task != "pusht" else None, w, h, camera, links)
            draw(states[0], trail[:1], np.zeros(1, dtype=np.int64))  # warm-up (context, first layout)
            cells.append(f"{_fps(draw, states, trail):.1f} fps")
            close()
        print(f"| {label} | {' | '.join(cells)} |")

    draw, close = scene_drawer("avoiding", physics, 320, 240, "top")
    clip = Clip(tracks, "benchmark: 6 panels")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        frames = render_clip(clip, draw)
        t1 = time.perf_counter()
        mp4 = write_mp4(frames, Path(tmp) / "six.mp4", 10)
        t2 = time.perf_counter()
        write_gif(frames, Path(tmp) / "six.gif", 10)
        t3 = time.perf_counter()
        size = mp4.stat().st_size
    close()
    steps = max(t.length for t in tracks) - 1
    print(f"\n6 panels x {steps} steps at 320x240 (d3il, top camera): draw + compose {t1 - t0:.1f} s, "
          f"MP4 {t2 - t1:.1f} s ({size / 1e6:.2f} MB), GIF {t3 - t2:.1f} s; total {t3 - t0:.1f} s (goal: under 60 s)")


if __name__ == "__main__":
    main()
