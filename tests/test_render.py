"""Videos of stored episodes and of intervention branches (tasks/scenes.py, protocols/render.py, `slfm render`)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_errors import single_error
from tiny import train_avoiding
from typer.testing import CliRunner

from protocols import video
from protocols.render import ReproductionError, VideoOptions, episode_track, parse_ids
from slfm_cli.cli import app
from slfm_cli.core.config import ConfigError
from slfm_cli.core.tables import read_table, write_table
from tasks.avoiding_scene import obstacle_table
from tasks.avoiding_task import AvoidingTask
from tasks.data_root import d3il_models_dir

runner = CliRunner()
TASK = AvoidingTask()
REPO = Path(__file__).resolve().parents[1]
MODELS = d3il_models_dir()
needs_models = pytest.mark.skipif(not MODELS.is_dir(), reason=f"D3IL model files not found at {MODELS}")


def _gl_problem() -> str | None:
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        mujoco.Renderer(model, 16, 16).close()
    except Exception as exc:  # any GL failure means: no headless rendering here
        return f"no headless OpenGL (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {str(exc)[:120]}"
    return None


GL_PROBLEM = _gl_problem()
needs_gl = pytest.mark.skipif(GL_PROBLEM is not None, reason=GL_PROBLEM or "")


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.parquet"))}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny point-mass SL-FM and FM, deployed (3 episodes) and intervened on (2 band states)."""
    root = tmp_path_factory.mktemp("render")
    out = {}
    for method, run in train_avoiding(root).items():
        tables = root / f"tables-{method}"
        deploy = runner.invoke(app, ["deploy", "--checkpoint", str(run), "--out", str(tables),
                                     "--episodes", "3", "--no-progress"])
        assert deploy.exit_code == 0, deploy.output
        result = runner.invoke(app, ["intervene", "--checkpoint", str(run), "--out", str(tables),
                                     "--states", "2", "--entropy-threshold", "0", "--no-progress"])
        assert result.exit_code == 0, result.output
        out[method] = (run, tables)
    return out


def _branch_video(runs, method, tmp_path, *extra):
    ck, tables = runs[method]
    table = next(tables.glob("avoiding_interventions-*.parquet"))
    result = runner.invoke(app, ["render", str(table), "--checkpoint", str(ck), "--states", "0", "--out",
                                 str(tmp_path), "--no-progress", "--no-gif", *extra])
    assert result.exit_code == 0, result.output
    return table, next(tmp_path.glob("branches-*.mp4"))


# --- branch videos ---------------------------------------------------------------------------------

def test_branch_panels_agree_until_the_window_opens_then_differ(runs, tmp_path):
    from protocols.render import branch_clip, render_clip
    from tasks.avoiding_pointmass import PointMassPhysics
    from tasks.registry import load_checkpoint

    ck_path, tables = runs["slfm"]
    table = next(tables.glob("avoiding_interventions-*.parquet"))
    df, meta = read_table(table)
    rows = df[df.state_id == 0]
    decision_step = int(rows.decision_step.iloc[0])
    evaluation = TASK.on_physics(PointMassPhysics())
    sim = evaluation.make()
    clip = branch_clip(load_checkpoint(ck_path), TASK, evaluation, rows, meta["intervene"], sim)
    assert clip.shared_prefix == decision_step + 1
    draw, close = TASK.scene(sim, 160, 120, "top")
    frames = render_clip(clip, draw)
    close()
    K = 4

    def panel(t, i):
        r, c = video.panel_box(i, K, (120, 160))
        return frames[t][r, c]

    for t in range(decision_step + 1):
        for i in range(1, K):
            assert np.array_equal(panel(t, i), panel(t, 0)), (t, i)
    changed = rows[rows.intervention == "change_handle"]
    parted = changed[changed.future_sep_m > 0]
    assert len(parted), "the tiny run's handles should move the branches apart"
    a, b = int(parted.handle_a.iloc[0]), int(parted.handle_b.iloc[0])
    after = range(decision_step + 1, len(frames))
    assert any(not np.array_equal(panel(t, a), panel(t, b)) for t in after)
    # the orange window frame marks the steps inside the window, in every panel
    window_end = decision_step + meta["intervene"]["window"] * ck_path_execute(meta)
    r, c = video.panel_box(0, K, (120, 160))
    border = (r.start - 1, c.start)
    assert tuple(frames[decision_step + 1][border]) == video.WINDOW_COLOUR
    assert tuple(frames[decision_step][border]) != video.WINDOW_COLOUR
    if window_end + 1 < len(frames):
        assert tuple(frames[window_end + 1][border]) != video.WINDOW_COLOUR
    # the video written by the command holds one frame per step of the longest branch
    _, mp4 = _branch_video(runs, "slfm", tmp_path)
    assert len(video.read_mp4(mp4)) == len(frames)


def ck_path_execute(meta) -> int:
    return int(meta["config"]["data"]["execute_steps"])


def test_branch_video_of_a_method_without_handles(runs, tmp_path):
    _, mp4 = _branch_video(runs, "fm", tmp_path)
    assert len(video.read_mp4(mp4)) > 1
    assert mp4.with_suffix(".png").is_file()


def test_rendering_leaves_the_tables_byte_identical(runs, tmp_path):
    _, tables = runs["slfm"]
    before = _digest(tables)
    _branch_video(runs, "slfm", tmp_path)
    episodes = next(tables.glob("avoiding_episodes-*.parquet"))
    result = runner.invoke(app, ["render", str(episodes), "--episodes", "0-1", "--out", str(tmp_path / "e"),
                                 "--no-progress"])
    assert result.exit_code == 0, result.output
    assert _digest(tables) == before
    assert sorted(p.name for p in (tmp_path / "e").iterdir()) == sorted(
        f"episode-slfm-s0-e{e}.{ext}" for e in (0, 1) for ext in ("mp4", "gif", "png", "json"))


def test_a_checkpoint_of_another_run_is_refused(runs, tmp_path):
    table = next(runs["slfm"][1].glob("avoiding_interventions-*.parquet"))
    result = runner.invoke(app, ["render", str(table), "--checkpoint", str(runs["fm"][0]), "--out",
                                 str(tmp_path / "v")])
    single_error(result, "not the run that made")
    assert "differs at method" in result.output
    assert not list((tmp_path / "v").glob("*.mp4"))


def test_a_checkpoint_of_the_same_config_with_other_weights_is_refused(runs, tmp_path):
    ck, tables = runs["slfm"]
    table = next(tables.glob("avoiding_interventions-*.parquet"))
    df, meta = read_table(table)
    assert isinstance(meta["checkpoint_sha256"], str)  # the table records the weights it came from
    forged = tmp_path / table.name
    write_table(df, forged, meta["kind"], meta["config"], {"intervene": meta["intervene"],
                                                           "checkpoint_sha256": "0" * 64})
    result = runner.invoke(app, ["render", str(forged), "--checkpoint", str(ck), "--out", str(tmp_path / "v")])
    single_error(result, "not the one that made", "its weights differ")
    assert not list((tmp_path / "v").glob("*.mp4"))


def test_a_table_the_checkpoint_does_not_reproduce_is_refused(runs, tmp_path):
    ck, tables = runs["slfm"]
    table = next(tables.glob("avoiding_interventions-*.parquet"))
    df, meta = read_table(table)
    df.loc[df.state_id == 0, "route_a"] = "999"
    forged = tmp_path / table.name
    write_table(df, forged, meta["kind"], meta["config"], {"intervene": meta["intervene"]})
    result = runner.invoke(app, ["render", str(forged), "--checkpoint", str(ck), "--out", str(tmp_path / "v")])
    single_error(result, "the table stores route 999")
    assert not list((tmp_path / "v").glob("*.mp4"))


# --- free episodes ---------------------------------------------------------------------------------

def test_an_episode_renders_to_identical_frames_twice(runs, tmp_path):
    from protocols.render import Clip, render_clip
    from tasks.avoiding_pointmass import PointMassPhysics

    _, tables = runs["slfm"]
    steps, meta = read_table(next(tables.glob("avoiding_steps-*.parquet")))
    episodes, _ = read_table(next(tables.glob("avoiding_episodes-*.parquet")))
    sim = TASK.on_physics(PointMassPhysics()).make()
    row = next(episodes.itertuples())
    execute = meta["config"]["data"]["execute_steps"]
    frames = []
    for _ in range(2):
        track = episode_track(TASK, sim, steps[steps.episode == row.episode], row, execute)
        draw, close = TASK.scene(sim, 160, 120, "top")
        frames.append(render_clip(Clip([track], "h"), draw))
        close()
    assert len(frames[0]) == int(row.steps) + 1
    assert all(np.array_equal(a, b) for a, b in zip(*frames, strict=True))
    assert not np.array_equal(frames[0][0], frames[0][-1])  # the TCP moves


def test_tampered_positions_are_refused(runs, tmp_path):
    _, tables = runs["slfm"]
    steps_path = next(tables.glob("avoiding_steps-*.parquet"))
    for path in tables.glob("avoiding_*-slfm-s0.parquet"):
        df, meta = read_table(path)
        if path == steps_path:
            df.loc[(df.episode == 0) & (df.step == 3), "x"] += 0.01
        write_table(df, tmp_path / path.name, meta["kind"], meta["config"],
                    {k: v for k, v in meta.items() if k not in ("kind", "config", "commit", "versions")})
    result = runner.invoke(app, ["render", str(tmp_path / steps_path.name), "--out", str(tmp_path / "v")])
    single_error(result, "episode 0, step 3", "the table stores")
    assert not list((tmp_path / "v").glob("*.mp4"))


def test_mp4_holds_every_step_and_the_gif_is_smaller(runs, tmp_path):
    _, tables = runs["fm"]
    episodes, _ = read_table(next(tables.glob("avoiding_episodes-*.parquet")))
    result = runner.invoke(app, ["render", str(next(tables.glob("avoiding_steps-*.parquet"))), "--episodes", "1",
                                 "--out", str(tmp_path), "--no-progress", "--fps", "12"])
    assert result.exit_code == 0, result.output
    mp4 = tmp_path / "episode-fm-s0-e1.mp4"
    frames = video.read_mp4(mp4)
    assert len(frames) == int(episodes.steps[episodes.episode == 1].iloc[0]) + 1
    assert frames[0].shape[0] % 16 == 0 and frames[0].shape[1] % 16 == 0
    gif = tmp_path / "episode-fm-s0-e1.gif"
    assert gif.stat().st_size > 0
    from PIL import Image

    with Image.open(gif) as im:
        assert im.size == (frames[0].shape[1] // video.GIF_SCALE, frames[0].shape[0] // video.GIF_SCALE)
    assert not list(tmp_path.glob(".*partial*"))


# --- options and errors ----------------------------------------------------------------------------

def test_parse_ids():
    assert parse_ids("3", "--episodes") == [3]
    assert parse_ids("0,2, 5", "--episodes") == [0, 2, 5]
    assert parse_ids("1-3,2", "--states") == [1, 2, 3]
    for bad in ("", "a", "3-1", "-2", "0-100"):
        with pytest.raises(ConfigError):
            parse_ids(bad, "--episodes")


@pytest.mark.parametrize("kwargs", [{"width": 8}, {"height": 5000}, {"fps": 0}, {"camera": "side"}])
def test_bad_video_options(kwargs):
    with pytest.raises(ConfigError):
        VideoOptions(**kwargs)


@pytest.mark.parametrize("args,needle", [
    (["--episodes", "7"], "not in the table"),
    (["--fps", "0"], "--fps"),
    (["--camera", "side"], "--camera"),
])
def test_cli_errors(runs, tmp_path, args, needle):
    table = next(runs["slfm"][1].glob("avoiding_episodes-*.parquet"))
    single_error(runner.invoke(app, ["render", str(table), "--out", str(tmp_path / "v"), *args]), needle)
    assert not list((tmp_path / "v").glob("*.mp4")) if (tmp_path / "v").exists() else True


def test_cli_refuses_other_files(runs, tmp_path):
    single_error(runner.invoke(app, ["render", str(tmp_path / "none.parquet")]), "not found")
    other = tmp_path / "other.parquet"
    write_table(pd.DataFrame({"a": [1]}), other, "avoiding_sources")
    single_error(runner.invoke(app, ["render", str(other)]), "not a table slfm renders")
    renamed = tmp_path / "samples.parquet"
    write_table(pd.DataFrame({"a": [1]}), renamed, "crossing_samples")
    single_error(runner.invoke(app, ["render", str(renamed)]), "is named crossing_samples-TAG.parquet")
    table = next(runs["slfm"][1].glob("avoiding_interventions-*.parquet"))
    single_error(runner.invoke(app, ["render", str(table)]), "needs --checkpoint")


def _render_in_subprocess(args, env_extra):
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"} | env_extra
    code = "from slfm_cli.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, "render", *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=300)


def test_an_unknown_gl_platform_is_one_error_line(runs, tmp_path):
    table = next(runs["slfm"][1].glob("avoiding_episodes-*.parquet"))
    proc = _render_in_subprocess([table, "--out", tmp_path / "v"], {"MUJOCO_GL": "bogus"})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1 and lines[0].startswith("error: MUJOCO_GL=bogus"), proc.stderr
    assert "apt-get install" in lines[0]
    assert not (tmp_path / "v").exists()


# --- the D3IL scene --------------------------------------------------------------------------------

@needs_models
@needs_gl
def test_d3il_reset_frame_puts_obstacles_and_finish_line_where_the_geometry_does():
    from tasks.avoiding import SUCCESS_Y, make_physics
    from tasks.scenes import D3ILScene

    physics = make_physics("d3il", 0.025)
    scene = D3ILScene(physics, 320, 240, "top")
    image = scene.frame(physics.initial_states(1)[0]).astype(np.int16)
    obstacles = obstacle_table(0.025)
    tops = scene.project(np.array([[x, y, h] for _, x, y, _, h in obstacles]))
    for (name, *_), (col, row) in zip(obstacles, tops, strict=True):
        r, g, b = image[int(round(row)), int(round(col))]
        assert r > 200 and g < 90 and b < 90, (name, col, row, (r, g, b))
    # y points up the image, x to the right: the third row above the first, its 'top' obstacle left
    assert tops[3][1] < tops[0][1] and tops[3][0] < tops[4][0] < tops[5][0]
    col, row = scene.project(np.array([[0.5, SUCCESS_Y, 0.005]]))[0]
    r, g, b = image[int(round(row)), int(round(col))]
    assert g > r + 20 and g > b + 20, (r, g, b)  # the green finish line
    far = scene.project(np.array([[0.5, SUCCESS_Y + 0.05, 0.0]]))[0]
    r2, g2, b2 = image[int(round(far[1])), int(round(far[0]))]
    assert not (g2 > r2 + 20 and g2 > b2 + 20)  # and only there
    scene.close()


@needs_models
@needs_gl
def test_d3il_frames_are_deterministic_and_follow_the_state():
    from tasks.avoiding import AvoidingEnv, make_physics
    from tasks.scenes import D3ILScene

    physics = make_physics("d3il", 0.025)
    env = AvoidingEnv(1, physics)
    env.reset()
    start = env.snapshot().physics[0]
    for _ in range(8):
        env.step_to(np.array([[0.45, -0.2]]))
    moved = env.snapshot().physics[0]
    scene = D3ILScene(physics, 160, 120, "top")
    a, b, c = scene.frame(start), scene.frame(moved), scene.frame(start)
    assert np.array_equal(a, c) and not np.array_equal(a, b)
    scene.close()


@needs_models
@needs_gl
def test_an_unusable_egl_device_is_one_error_line(tmp_path):
    steps = REPO / "results" / "avoiding-d3il-paper" / "avoiding_steps-fm-s1.parquet"
    if not steps.is_file():
        pytest.skip(f"committed d3il table missing: {steps}")
    proc = _render_in_subprocess([steps, "--out", tmp_path / "v"], {"MUJOCO_GL": "egl",
                                                                     "MUJOCO_EGL_DEVICE_ID": "999"})
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: cannot open an offscreen OpenGL context") and "apt-get" in lines[0]
    assert not list((tmp_path / "v").glob("*.mp4"))


def test_pusht_frames_draw_the_stored_pose():
    from tasks.scenes import PushTScene

    scene = PushTScene(128, 128)
    a = scene.frame(np.array([100.0, 100.0]), np.array([256.0, 256.0, 0.3]))
    b = scene.frame(np.array([100.0, 100.0]), np.array([256.0, 256.0, 0.3]))
    c = scene.frame(np.array([400.0, 100.0]), np.array([256.0, 256.0, 0.3]))
    assert a.shape == (128, 128, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    scene.close()


def test_episode_track_refuses_missing_rows():
    from tasks.avoiding_pointmass import PointMassPhysics

    row = pd.DataFrame({"episode": [4], "steps": [3], "success": [False], "collision": [False], "route": ["---"],
                        "handles": [[0]]}).itertuples().__next__()
    with pytest.raises(ReproductionError, match="no rows of episode 4"):
        episode_track(TASK, TASK.on_physics(PointMassPhysics()).make(),
                      pd.DataFrame(columns=["step", "des_x", "des_y", "x", "y"]), row, 4)


# --- route control -----------------------------------------------------------------------------------

def test_control_clip_replays_the_stored_held_out_rollout(runs):
    from protocols.control import TaskEvaluation, schedule_paths
    from protocols.render import control_track
    from tasks.avoiding import label_route
    from tasks.avoiding_pointmass import PointMassPhysics
    from tasks.registry import load_checkpoint

    ck = load_checkpoint(runs["slfm"][0])
    evaluation = TASK.on_physics(PointMassPhysics())
    sim = evaluation.make()
    schedule = np.array([[1, 2, 0, 3]])
    stored = schedule_paths(ck, TaskEvaluation(TASK, evaluation), 0, schedule, np.array([1000]), 5)[0]
    path = np.asarray(stored["path"], dtype=np.float32).reshape(-1, 2)
    row = pd.DataFrame([{"target": label_route(path[1:]), "schedule": "1203", "path_episode": 1000,
                         "path": stored["path"]}]).itertuples().__next__()
    meta = {"every": 5, "seed": 0, "source_noise": "stream"}
    track = control_track(ck, TASK, row, meta, sim)
    assert track.length == len(path)
    steps = np.arange(1, track.length)
    assert np.array_equal(track.colours[steps], np.asarray(stored["path_handle"]))  # the handle of each step
    forged = row._replace(path=(path + np.float32(0.001)).reshape(-1).tolist())
    with pytest.raises(ReproductionError, match="does not give the stored path"):
        control_track(ck, TASK, forged, meta, sim)
    with pytest.raises(ReproductionError):
        control_track(ck, TASK, row, {**meta, "seed": 1}, sim)  # another stream family


# --- the crossing diagnostic ---------------------------------------------------------------------------

def test_crossing_video_draws_each_euler_step(tmp_path):
    from protocols.render import CROSSING_HOLD

    run, results = tmp_path / "run", tmp_path / "results"
    assert runner.invoke(app, ["train", "--task", "crossing", "--method", "slfm", "--epochs", "2", "--out", str(run),
                               "--no-progress"]).exit_code == 0
    assert runner.invoke(app, ["deploy", "--checkpoint", str(run), "--out", str(results), "--samples", "50",
                               "--paths", "6"]).exit_code == 0
    before = _digest(results)
    result = runner.invoke(app, ["render", str(results / "crossing_samples-slfm-s0.parquet"), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert _digest(results) == before
    paths, _ = read_table(results / "crossing_paths-slfm-s0.parquet")
    frames = video.read_mp4(results / "videos" / "crossing-slfm-s0.mp4")
    assert len(frames) == (int(paths.step.max()) + 1) * CROSSING_HOLD
    first, last = frames[0].astype(np.int16), frames[-1].astype(np.int16)
    assert np.abs(first - last).mean() > 1.0  # the paths grow from the sources


def test_a_table_made_before_a_config_key_existed_still_matches_its_checkpoint(runs):
    """A key added later (at its old-behaviour default) is missing from older tables' stored configs."""
    import json

    from protocols.render import check_table_checkpoint
    from slfm_cli.core import checkpoint

    ck = checkpoint.load(runs["slfm"][0])
    stored = json.loads(json.dumps(ck.cfg.to_dict()))
    del stored["train"]["ema_decay"]
    check_table_checkpoint(ck, {"config": stored}, Path("t.parquet"))
    stored["train"]["ema_decay"] = 0.5
    with pytest.raises(ConfigError, match=r"differs at train.ema_decay"):
        check_table_checkpoint(ck, {"config": stored}, Path("t.parquet"))
