"""The d3il backend against D3IL's own environment, and its contract details.

Reference: `shared/data/d3il/reference/real_env_replay.npz`, made by running D3IL's released
environment on every demonstration's recorded setpoints (see shared/data/README.md).
"""

from __future__ import annotations

import shutil

import mujoco
import numpy as np
import pytest
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from tasks.avoiding import make_physics
from tasks.avoiding_d3il import INIT_QPOS, MODEL_FILES, ModelFilesError, read_model_files
from tasks.avoiding_data import load_avoiding_demos
from tasks.avoiding_replay import replay
from tasks.d3il_ik import tool_pose
from tasks.data_root import avoiding_data_dir, d3il_models_dir, resolve_data_root

MODELS = d3il_models_dir()
REFERENCE = resolve_data_root() / "d3il" / "reference" / "real_env_replay.npz"
needs_models = pytest.mark.skipif(not MODELS.is_dir(), reason=f"D3IL model files not found at {MODELS}")
needs_reference = pytest.mark.skipif(
    not (REFERENCE.is_file() and avoiding_data_dir().is_dir()),
    reason=f"D3IL reference replay or demonstrations not found ({REFERENCE})")
# the three demos whose rod passes within 0.04 m of a level-3 centre: the recordings were made
# with radius 0.03, so with the released 0.025 they leave the recording (spec section 3)
R3_SENSITIVE = {"env_014_00", "env_020_00", "env_045_00"}


@pytest.fixture(scope="module")
def demos():
    return load_avoiding_demos(avoiding_data_dir())


def _route(mode_bits: np.ndarray) -> str:
    out = ""
    for lo, hi in ((0, 2), (2, 5), (5, 9)):
        on = np.flatnonzero(mode_bits[lo:hi])
        out += str(on[0]) if len(on) else "-"
    return out


@needs_models
@needs_reference
@pytest.mark.parametrize("radius,tag", [(0.03, "r030"), (0.025, "r025")])
def test_replay_of_all_96_demos_matches_d3ils_environment(demos, radius, tag):
    """All 96 recorded setpoint sequences, one batch: observations, done step, success, collision, route."""
    reference = np.load(REFERENCE, allow_pickle=False)
    physics = make_physics("d3il", radius)
    steps, episodes = replay(physics, [d.commanded for d in demos])
    physics.close()
    worst = 0.0
    for i, demo in enumerate(demos):
        key = f"{tag}/{demo.name}/"
        done = reference[key + "done"]
        k = int(np.argmax(done))  # D3IL's first step returning done
        assert done.any()
        mine = steps[steps.episode == i]
        ep = episodes.iloc[i]
        assert ep.steps == k + 1, demo.name
        assert bool(ep.success) == bool(reference[key + "success"][k]), demo.name
        # D3IL ends an episode on success, a rod-obstacle contact, or the step limit
        assert bool(ep.collision) == (not reference[key + "success"][k] and k + 1 < 250), demo.name
        assert ep.route == _route(reference[key + "mode"][k]), demo.name
        err = np.abs(mine[["obs_x", "obs_y"]].to_numpy() - reference[key + "obs"][: k + 1]).max()
        worst = max(worst, err)
        assert err <= 1e-5, (demo.name, err)
    assert worst > 0 or radius == 0.03  # the table-contact demos differ at round-off (spec section 9)


@needs_models
@needs_reference
def test_released_radius_is_what_separates_the_three_sensitive_demos(demos):
    """With 0.025 the three level-3-sensitive demos leave the recordings; with 0.03 none does."""
    picked = [d for d in demos if d.name in R3_SENSITIVE]
    ends = {}
    for radius in (0.025, 0.03):
        physics = make_physics("d3il", radius)
        _, episodes = replay(physics, [d.commanded for d in picked])
        physics.close()
        ends[radius] = episodes
    # at 0.03 env_014 and env_020 touch an obstacle (as in D3IL); at 0.025 they pass
    assert ends[0.03].collision.sum() == 2 and ends[0.025].collision.sum() == 0


@needs_models
def test_reset_tcp_and_ik_chain_agree_with_mujoco():
    physics = make_physics("d3il")
    # the reset TCP every demonstration starts from (spec section 6.1), to round-off
    assert np.allclose(physics.initial_states(1)[0, physics.layout.tcp],
                       [0.5249284663407396, -0.27973672759214424, 0.12235930599088239], atol=1e-15, rtol=0)
    # the IK's URDF chain places the TCP where MuJoCo's tcp body is, for any joint vector
    rng = np.random.default_rng(0)
    data = mujoco.MjData(physics.model)
    for q in INIT_QPOS + rng.uniform(-0.3, 0.3, (5, 7)):
        data.qpos[:7] = q
        mujoco.mj_kinematics(physics.model, data)
        p, _ = tool_pose(q)
        assert np.abs(p[0] - data.xpos[physics.model.body("tcp").id]).max() < 1e-9


@needs_models
def test_altered_or_missing_model_files_are_refused(tmp_path):
    copy = tmp_path / "models"
    shutil.copytree(MODELS, copy)
    read_model_files(copy)  # the released files pass
    target = copy / "mj/robot/panda_rod_invisible.xml"
    target.write_bytes(target.read_bytes().replace(b"0.01 0.15", b"0.02 0.15"))  # a thicker rod
    with pytest.raises(ModelFilesError, match="differs from D3IL's released file"):
        read_model_files(copy)
    (copy / "mj/robot/assets/link3v.stl").unlink()
    with pytest.raises(ModelFilesError, match="missing"):
        read_model_files(copy)
    assert len(MODEL_FILES) == 13


def test_missing_model_files_give_one_error_line(tmp_path):
    (tmp_path / "d3il" / "models").mkdir(parents=True)
    result = CliRunner().invoke(app, ["replay", "--demos", "--backend", "d3il", "--data", str(tmp_path),
                                      "--out", str(tmp_path / "out")])
    single_error(result, "D3IL model file missing")
    assert not (tmp_path / "out").exists()


def test_replay_cli_on_a_setpoint_file(tmp_path):
    import pandas as pd

    t = np.arange(30)
    df = pd.DataFrame({"episode": np.repeat([0, 1], 30), "step": np.tile(t, 2),
                       "des_x": np.r_[0.525 + 0 * t, 0.525 + 0.003 * t], "des_y": np.tile(-0.28 + 0.01 * t, 2)})
    df.to_parquet(tmp_path / "sp.parquet")
    result = CliRunner().invoke(app, ["replay", "--setpoints", str(tmp_path / "sp.parquet"), "--backend",
                                      "pointmass", "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    steps = pd.read_parquet(tmp_path / "out" / "replay_steps-sp-pointmass-r0.025.parquet")
    episodes = pd.read_parquet(tmp_path / "out" / "replay_episodes-sp-pointmass-r0.025.parquet")
    assert len(episodes) == 2 and set(steps.columns) >= {"episode", "step", "obs_x", "obs_y", "done", "success",
                                                          "route"}
    # the straight line at x = 0.525 reaches y = 0.01: it latched level 1 right of the obstacle centre
    assert episodes.route[0][0] == "1" and (episodes.backend == "pointmass").all()
    bad = df.drop(columns="des_y")
    bad.to_parquet(tmp_path / "bad.parquet")
    result = CliRunner().invoke(app, ["replay", "--setpoints", str(tmp_path / "bad.parquet"), "--backend",
                                      "pointmass", "--out", str(tmp_path / "out2")])
    single_error(result, "lacks column")
    result = CliRunner().invoke(app, ["replay", "--backend", "pointmass", "--out", str(tmp_path / "out3")])
    single_error(result, "exactly one of")
