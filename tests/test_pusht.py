"""PushT: the simulator against the recorded human data, snapshot/restore, batching, the contact
labels, the loader's refusals and the deploy/intervene/report commands on a tiny scripted run."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.data import DataError
from tasks.pusht import (
    AGENT_RADIUS,
    NO_CONTACT,
    SIDES,
    PushTEnv,
    contact_side,
    keypoints,
)
from tasks.pusht_data import load_pusht_demos, pusht_store, scripted_pusht_demos

STORE = pusht_store()
needs_data = pytest.mark.skipif(not STORE.is_dir(), reason=f"PushT human data not found at {STORE}")
runner = CliRunner()


@pytest.fixture(scope="module")
def demos():
    return load_pusht_demos(STORE)


@needs_data
def test_store_has_diffusion_policys_206_episodes(demos):
    assert len(demos) == 206 and sum(len(d) for d in demos) == 25650
    assert [d.reset_seed for d in demos[:3]] == [0, 1, 2]
    assert demos[0].obs.shape[1] == 20 and demos[0].actions.shape[1] == 2


@needs_data
def test_block_keypoints_reproduce_the_recorded_ones(demos):
    states = np.concatenate([d.states for d in demos])
    recorded = np.concatenate([d.obs[:, :18] for d in demos]).reshape(-1, 9, 2)
    err = np.abs(keypoints(states[:, 2:4], states[:, 4]) - recorded).max(axis=(1, 2))
    # measured: median 4e-4 px, 99th percentile 0.04 px (a few fast frames disagree by up to 2 px)
    assert np.median(err) < 1e-3 and np.percentile(err, 99) < 0.1


@needs_data
def test_recorded_episodes_replay_from_their_reset_seeds(demos):
    """Reset with seed i, send episode i's recorded targets: the recorded states come back
    (measured: 1.5e-5 px / rad at most, the float32 rounding of the stored states)."""
    chosen = [demos[i] for i in (0, 1, 2, 3, 4, 57, 205)]
    env = PushTEnv(first_seed=0)
    env.restore(env.initial_state(np.array([d.reset_seed for d in chosen])))
    worst = 0.0
    for t in range(max(len(d) for d in chosen)):
        s = env.state()
        for i, d in enumerate(chosen):
            if t < len(d):
                pose = np.r_[s.agent[i], s.block[i, :2], np.mod(s.block[i, 2], 2 * np.pi)]
                worst = max(worst, float(np.abs(pose - d.states[t]).max()))
        targets = np.stack([d.actions[min(t, len(d) - 1)] for d in chosen])
        env.step(targets, active=np.array([t < len(d) - 1 for d in chosen]))
    assert worst < 1e-4


def _drive(env: PushTEnv, n_steps: int, phase: float = 0.0) -> list[np.ndarray]:
    """Deterministic circling targets; the observations after every step."""
    out = []
    for t in range(n_steps):
        angle = 0.08 * t + phase
        centre = env.state().block[:, :2]
        out.append(env.step(centre + 60 * np.array([[np.cos(angle), np.sin(angle)]])).obs)
    return out


def test_restored_snapshot_continues_bit_for_bit():
    env = PushTEnv(first_seed=100_000)
    env.restore(env.initial_state(np.arange(3)))
    _drive(env, 30)
    snap = env.snapshot()
    reference = _drive(env, 40)
    ref_state = env.snapshot()
    for fresh in (PushTEnv(first_seed=100_000), env):  # rebuilt by replay; and in the env that moved on
        fresh.restore(snap)
        again = _drive(fresh, 40)
        assert all(np.array_equal(a, b) for a, b in zip(reference, again, strict=True))
        for name in ("score", "coverage", "first_contact_side", "first_contact_step", "contact_steps", "agent",
                     "block"):
            assert np.array_equal(getattr(fresh.snapshot(), name), getattr(ref_state, name))


def test_a_row_taken_apart_continues_like_inside_the_batch():
    env = PushTEnv()
    env.restore(env.initial_state(np.arange(4)))
    _drive(env, 12)
    both = env.snapshot()
    batch = _drive(env, 20)
    single = PushTEnv()
    single.restore(both.take([2]))
    alone = _drive(single, 20)
    assert all(np.array_equal(a[2], b[0]) for a, b in zip(batch, alone, strict=True))


def test_contact_side_labels_each_face():
    block, angle = np.array([[256.0, 256.0]]), np.array([0.0])
    r = AGENT_RADIUS
    probes = {"cap": (0.0, -r), "right": (60 + r, 15.0), "foot": (0.0, 120 + r), "left": (-15 - r, 80.0)}
    for side, (x, y) in probes.items():
        assert SIDES[contact_side(block + [[x, y]], block, angle)[0]] == side
    assert contact_side(block + [[0.0, -r - 5]], block, angle)[0] == NO_CONTACT
    # a quarter turn carries the faces along: the cap's normal points along +x then
    turned = np.array([np.pi / 2])
    assert SIDES[contact_side(block + [[r, 0.0]], block, turned)[0]] == "cap"


def test_coverage_is_gym_pushts_and_reproducible():
    """Our convex-clip coverage against gym-pusht's shapely one along a trajectory that pushes the
    block over the goal (measured: within 5e-15); the goal pose covers the goal."""
    from tasks.pusht import GOAL_POSE, coverage, make_simulator

    sim = make_simulator()
    sim.reset(options={"reset_to_state": [100, 100, 230, 250, np.pi / 4 + 0.3]})
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(150):
        sim.step(np.array([256.0, 256.0]) + rng.normal(0, 80, 2))
        pose = np.array([sim.block.position[0], sim.block.position[1], sim.block.angle])
        ours = coverage(pose)
        assert abs(ours - sim._get_coverage()) < 1e-12 and ours == coverage(pose.copy())
        seen.append(ours)
    assert max(seen) > 0.3 and min(seen) < max(seen)
    assert coverage(np.array(GOAL_POSE)) == pytest.approx(1.0, abs=1e-12)
    assert coverage(np.array([60.0, 60.0, 0.0])) == 0.0


def test_main_side_is_the_side_touched_longest():
    from tasks.pusht import main_side

    counts = np.array([[0, 0, 0, 0], [3, 5, 0, 1], [2, 0, 0, 2]])
    assert main_side(counts).tolist() == [NO_CONTACT, 1, 0]


def test_scripted_demos_are_deterministic_and_touch_the_block():
    a, b = scripted_pusht_demos(3, 0, steps=40), scripted_pusht_demos(3, 0, steps=40)
    assert all(np.array_equal(x.obs, y.obs) and np.array_equal(x.actions, y.actions) for x, y in zip(a, b,
                                                                                                    strict=True))
    assert not np.array_equal(a[0].obs, scripted_pusht_demos(3, 1, steps=40)[0].obs)


# -- the loader's refusals -------------------------------------------------------------------
def _store(tmp_path, drop=None, n=12, ends=(5, 12), nan=False):
    import zarr

    path = tmp_path / "pusht" / "pusht_cchi_v7_replay.zarr"
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    arrays = {"data/state": np.zeros((n, 5), np.float32), "data/action": np.zeros((n, 2), np.float32),
              "data/keypoint": np.zeros((n, 9, 2), np.float32), "meta/episode_ends": np.asarray(ends, np.int64)}
    if nan:
        arrays["data/action"][3, 1] = np.nan
    for name, value in arrays.items():
        if name != drop:
            # every chunk on disk, as in Diffusion Policy's store (zarr skips chunks equal to the fill value)
            root.create_array(name, shape=value.shape, dtype=value.dtype,
                              config={"write_empty_chunks": True})[...] = value
    return path


@pytest.mark.parametrize("case, message", [
    ({"drop": "data/action"}, "lacks the array 'data/action'"),
    ({"ends": (5, 11)}, "must increase strictly and end at the frame count 12"),
    ({"ends": (7, 5)}, "must increase strictly"),
    ({"nan": True}, "'data/action' holds non-finite"),
])
def test_loader_refuses_a_broken_store(tmp_path, case, message):
    path = _store(tmp_path, **case)
    with pytest.raises(DataError, match=message):
        load_pusht_demos(path)
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "--task", "pusht", "--data", str(tmp_path), "--epochs", "1",
                                 "--out", str(out)])
    assert result.exit_code == 1 and message.split("'")[0] in result.output
    assert result.output.count("\n") == 1 and not (out / "model.safetensors").exists()


def test_loader_refuses_mismatched_lengths(tmp_path):
    import zarr

    path = _store(tmp_path)
    root = zarr.open_group(str(path), mode="a")
    del root["data/keypoint"]
    root.create_array("data/keypoint", shape=(11, 9, 2), dtype=np.float32)[...] = 0
    with pytest.raises(DataError, match="'data/keypoint' has shape"):
        load_pusht_demos(path)


def test_missing_store_names_the_fix(tmp_path):
    with pytest.raises(DataError, match="data.source=scripted"):
        load_pusht_demos(tmp_path / "nothing.zarr")


# -- commands on a tiny scripted run -----------------------------------------------------------
TINY = ["--set", "data.source=scripted", "--set", "data.n_demos=6", "--set", "model.width=32",
        "--set", "model.depth=1", "--set", "model.head_depth=0", "--set", "train.batch_size=128", "--epochs", "2"]


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pusht")
    for method in ("slfm", "fm", "dp-unet"):
        result = runner.invoke(app, ["train", "--task", "pusht", "--method", method, *TINY,
                                     "--out", str(root / method), "--no-progress"])
        assert result.exit_code == 0, result.output
    return root


def test_deploy_batched_equals_one_episode_at_a_time(tiny_runs):
    from protocols.deploy import deploy
    from slfm_cli.core import checkpoint as ck_mod
    from tasks.pusht_task import PushTTask

    ck = ck_mod.load(tiny_runs / "slfm")
    task = PushTTask()
    evaluation = task.evaluation(ck.cfg, {"max_steps": 40}, None)
    a, steps_a, _ = deploy(ck, task, evaluation, 0, 3, progress=False)
    b, steps_b, _ = deploy(ck, task, evaluation, 0, 3, progress=False, batch=False)
    columns = ["reset_seed", "max_coverage", "final_coverage", "success", "steps", "first_contact_side",
               "first_contact_step", "n_calls"]
    assert a[columns].equals(b[columns]) and steps_a.equals(steps_b)
    assert all(np.array_equal(x, y) for x, y in zip(a.handles, b.handles, strict=True))


def test_deploy_intervene_report_commands(tiny_runs, tmp_path):
    from slfm_cli.core.tables import read_table

    out = tmp_path / "results"
    for method in ("slfm", "fm", "dp-unet"):
        result = runner.invoke(app, ["deploy", "--checkpoint", str(tiny_runs / method), "--out", str(out),
                                     "--episodes", "3", "--no-progress"])
        assert result.exit_code == 0, result.output
    episodes, meta = read_table(out / "pusht_episodes-slfm-s0.parquet")
    assert episodes.reset_seed.tolist() == [100000, 100001, 100002]
    assert meta["backend"] == "gym-pusht" and "pymunk" in meta["simulator"]
    assert ((episodes.max_coverage >= 0) & (episodes.max_coverage <= 1)).all()
    touched = episodes.first_contact_side != "none"
    assert ((episodes.main_contact_side != "none") == touched).all()
    again = runner.invoke(app, ["deploy", "--checkpoint", str(tiny_runs / "slfm"), "--out", str(tmp_path / "again"),
                                "--episodes", "3", "--no-progress"])
    assert again.exit_code == 0
    rerun, _ = read_table(tmp_path / "again" / "pusht_episodes-slfm-s0.parquet")
    assert rerun.drop(columns="handles").equals(episodes.drop(columns="handles"))

    for method in ("slfm", "fm", "dp-unet"):
        result = runner.invoke(app, ["intervene", "--checkpoint", str(tiny_runs / method), "--out", str(out),
                                     "--states", "3", "--near", "150", "--window", "2", "--no-progress"])
        assert result.exit_code == 0, result.output
    pairs, _ = read_table(out / "pusht_interventions-slfm-s0.parquet")
    exact = pairs[pairs.intervention == "same_handle"]
    assert len(exact) == 3 * 4 and (exact.future_sep_px == 0).all() and (exact.block_sep_px == 0).all()
    assert (exact.side_a == exact.side_b).all() and not exact.strategy_changed.any()
    assert not exact.main_side_changed.any() and set(pairs.main_side_a) <= {"cap", "left", "right", "foot", "none"}
    assert set(pairs.intervention) == {"change_handle", "same_handle", "same_handle_new_noise"}
    assert exact.agent_path.map(len).gt(0).all()  # 3 states: all within the first PATH_STATES
    fm_pairs, _ = read_table(out / "pusht_interventions-fm-s0.parquet")
    assert set(fm_pairs.intervention) == {"noise_resample", "same_noise"}
    dp_pairs, _ = read_table(out / "pusht_interventions-dp-unet-s0.parquet")  # Diffusion Policy: noise only
    assert set(dp_pairs.intervention) == {"noise_resample", "same_noise"}
    assert not dp_pairs[dp_pairs.intervention == "same_noise"].strategy_changed.any()

    result = runner.invoke(app, ["report", str(out)])
    assert result.exit_code == 0, result.output
    assert "| slfm | cpu" not in result.output  # the tiny run is a custom recipe, labelled as such
    assert "0.852" in result.output and "0.801" in result.output  # the paper's numbers beside ours
    assert "| dp-unet | " in result.output  # Diffusion Policy's row, and its published rows beside it
    assert "| Diffusion Policy (CNN) | 0.95 | 0.91 |" in result.output and "Published, not run here" in result.output
    assert (out / "pusht_branches.png").exists()


def test_decision_comes_after_a_prefix_when_the_agent_starts_far(tiny_runs):
    from protocols.intervene import InterveneConfig, find_matched_states, parse_pairs
    from slfm_cli.core import checkpoint as ck_mod
    from tasks.pusht_task import PushTTask

    ck = ck_mod.load(tiny_runs / "slfm")
    task = PushTTask()
    cfg = InterveneConfig(pairs=parse_pairs("all", 4), n_states=6, candidates=12)
    states = find_matched_states(ck, cfg, task.protocol({"near": 40.0}), task.evaluation(ck.cfg, {}, None))
    # the agent starts > 40 px away in most test seeds: those decisions need a prefix
    assert len(states) and (states.decision_step > 0).any()
    assert (states.decision_step == states.decision_call * 8).all()


def test_intervene_refuses_avoiding_options_and_bad_near(tiny_runs, tmp_path):
    result = runner.invoke(app, ["intervene", "--checkpoint", str(tiny_runs / "slfm"), "--out", str(tmp_path),
                                 "--decision", "depth"])
    assert result.exit_code == 1 and "--decision: not options of task 'pusht'" in result.output
    result = runner.invoke(app, ["intervene", "--checkpoint", str(tiny_runs / "slfm"), "--out", str(tmp_path),
                                 "--near", "10"])
    assert result.exit_code == 1 and "--near must lie in (15, 512]" in result.output
    result = runner.invoke(app, ["intervene", "--task", "avoiding", "--checkpoint", str(tiny_runs / "slfm"),
                                 "--out", str(tmp_path)])
    assert result.exit_code == 1 and "trained on task 'pusht', not 'avoiding'" in result.output
    assert not list(tmp_path.glob("*.parquet"))


def test_sources_and_their_report_section(tiny_runs, tmp_path):
    result = runner.invoke(app, ["sources", "--checkpoint", str(tiny_runs / "slfm"), "--out", str(tmp_path),
                                 "--states", "12"])
    assert result.exit_code == 0, result.output
    from slfm_cli.report import build_report

    text = build_report([tmp_path], tmp_path)
    rows = [line for line in text.split("## Source separation of the handles (PushT)")[1].splitlines()
            if line.startswith("| SL-FM")]
    assert len(rows) == 1 and "| 1 | 12 |" in rows[0]


def test_deploy_video_draws_each_stored_pose(tiny_runs, tmp_path):
    from protocols import video
    from slfm_cli.core.tables import read_table

    out = tmp_path / "results"
    result = runner.invoke(app, ["deploy", "--checkpoint", str(tiny_runs / "slfm"), "--out", str(out),
                                 "--episodes", "2", "--video", "1", "--no-progress"])
    assert result.exit_code == 0, result.output
    episodes, _ = read_table(out / "pusht_episodes-slfm-s0.parquet")
    frames = video.read_mp4(out / "videos" / "episode-slfm-s0-e0.mp4")
    assert len(frames) == int(episodes.steps.iloc[0]) + 1  # the reset, then every step
    assert (out / "videos" / "episode-slfm-s0-e0.png").is_file()
    assert not (out / "videos" / "episode-slfm-s0-e1.mp4").exists()


def test_intervene_video_panels_share_the_prefix(tiny_runs, tmp_path):
    from protocols.render import branch_clip, render_clip
    from slfm_cli.core.checkpoint import load
    from slfm_cli.core.tables import read_table
    from tasks.pusht_task import PushTTask

    out = tmp_path / "results"
    result = runner.invoke(app, ["intervene", "--checkpoint", str(tiny_runs / "slfm"), "--out", str(out),
                                 "--states", "1", "--near", "150", "--window", "2", "--video", "1", "--no-progress"])
    assert result.exit_code == 0, result.output
    table = next(out.glob("pusht_interventions-*.parquet"))
    assert next((out / "videos").glob("branches-*.mp4")).stat().st_size > 0
    df, meta = read_table(table)
    task = PushTTask()
    ck = load(tiny_runs / "slfm")
    evaluation = task.evaluation(ck.cfg, task.stored_evaluation(meta, df), None)
    sim = evaluation.make()
    clip = branch_clip(ck, task, evaluation, df[df.state_id == df.state_id.iloc[0]], meta["intervene"], sim)
    draw, close = task.scene(sim, 64, 64, "top")
    frames = render_clip(clip, draw)
    close()
    from protocols import video

    boxes = [video.panel_box(i, len(clip.tracks), (64, 64)) for i in range(len(clip.tracks))]
    for t in range(clip.shared_prefix):
        assert all(np.array_equal(frames[t][boxes[0]], frames[t][b]) for b in boxes[1:])


def test_training_length_section_on_planted_runs(tmp_path):
    from slfm_cli.report.pusht import training_length_section

    rows = [{"method": m, "recipe_preset": "cpu", "epochs": e, "seed": s, "episode": i,
             "max_coverage": cov + 0.01 * s, "success": cov > 0.8,
             "machine": "AMD EPYC (AVX512)" if e == 200 else "Intel Xeon (AVX512)"}
            for m, curve in (("dp", {200: 0.6, 1000: 0.8}), ("fm", {200: 0.8}))
            for e, cov in curve.items() for s in ((0, 1) if e == 200 else (0,)) for i in range(4)]
    text = training_length_section(pd.DataFrame(rows), tmp_path)
    assert "| dp | cpu | 200 | 2 | 0.605 ± 0.007 | 0.600 (s0), 0.610 (s1) | 0.000 ± 0.000 | AMD EPYC (AVX512) |" in text
    assert "| dp | cpu | 1000 | 1 | 0.800 | 0.800 (s0) | 0.000 | Intel Xeon (AVX512) |" in text
    assert "| fm |" not in text  # one length only: no curve
    assert (tmp_path / "pusht_training_length.png").is_file()
    assert training_length_section(pd.DataFrame(rows)[lambda d: d.method == "fm"], tmp_path / "none") == ""


def test_a_longer_run_continues_the_shorter_and_the_report_draws_the_curve(tiny_runs, tmp_path):
    import shutil

    longer = tmp_path / "fm-longer"
    shutil.copytree(tiny_runs / "fm", longer)
    result = runner.invoke(app, ["train", "--task", "pusht", "--method", "fm", *TINY[:-2], "--epochs", "3",
                                 "--out", str(longer), "--resume", "--no-progress"])
    assert result.exit_code == 0, result.output
    for ck, folder in ((tiny_runs / "fm", tmp_path / "e2"), (longer, tmp_path / "e3")):
        result = runner.invoke(app, ["deploy", "--checkpoint", str(ck), "--out", str(folder), "--episodes", "2",
                                     "--no-progress"])
        assert result.exit_code == 0, result.output
        result = runner.invoke(app, ["intervene", "--checkpoint", str(ck), "--out", str(folder), "--states", "2",
                                     "--near", "150", "--window", "2", "--no-progress"])
        assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["report", str(tmp_path / "e2"), str(tmp_path / "e3"), "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    assert "## PushT: coverage against training length" in result.output
    assert " | 2 | 1 | " in result.output and " | 3 | 1 | " in result.output
    assert (tmp_path / "r" / "pusht_training_length.png").is_file()
    # the same seed's protocol at two lengths: two rows per intervention, each with its own pairs
    protocol = [line for line in result.output.splitlines() if line.startswith("| fm | ") and "near<=150px" in line]
    recipes = {line.split(" | ")[1] for line in protocol}
    assert len(recipes) == 2 and all(r.endswith((", 2 epochs", ", 3 epochs")) for r in recipes)
    assert len(protocol) == 4 and all(line.split(" | ")[4] == "1" for line in protocol)  # one seed each, not pooled


def test_protocol_rows_and_branch_figure_keep_training_lengths_apart(tmp_path):
    from slfm_cli.report.pusht import pusht_intervention_section

    path = [float(v) for v in np.arange(6)]
    rows = [{"method": "fm", "seed": 0, "state_id": k, "decision_rule": "near<=60px", "decision_step": 8 * k,
             "decision_state": f"{epochs}/{k}", "intervention": kind, "handle_a": -1, "handle_b": -1,
             "side_a": "cap", "side_b": "left" if kind == "noise_resample" and epochs == 1000 else "cap",
             "strategy_changed": kind == "noise_resample" and epochs == 1000, "future_sep_px": 1.0,
             "block_sep_px": 0.5, "agent_path": path[:4], "block_path": path,
             "recipe": f"cpu, {epochs} epochs", "recipe_preset": "cpu", "epochs": epochs}
            for epochs in (1000, 200) for k in range(3) for kind in ("noise_resample", "same_noise")]
    text = pusht_intervention_section(pd.DataFrame(rows), tmp_path)
    lines = [line for line in text.splitlines() if line.startswith("| fm | ")]
    assert [line.split(" | ")[1:4] for line in lines] == [
        ["cpu, 200 epochs", "near<=60px", "noise_resample"], ["cpu, 200 epochs", "near<=60px", "same_noise"],
        ["cpu, 1000 epochs", "near<=60px", "noise_resample"], ["cpu, 1000 epochs", "near<=60px", "same_noise"]]
    # per row: 1 seed, 3 pairs, 3 states; the 1000-epoch noise redraws change every strategy, the 200-epoch none
    assert [line.split(" | ")[4:7] for line in lines] == [["1", "3", "3"]] * 4
    assert lines[0].split(" | ")[8].startswith("0.000") and lines[2].split(" | ")[8].startswith("1.000")
    assert (tmp_path / "pusht_branches.png").is_file() and "each method and recipe" in text
