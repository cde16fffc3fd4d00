"""Values that load but are wrong: complex or absurdly large demonstration data, a
normaliser that would overflow, non-finite weights, non-finite setpoints. Each is refused with one
line before any garbage is computed or any file is written."""

from __future__ import annotations

import json
import os
import pickle
import struct

import numpy as np
import pytest
from cli_errors import single_error
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import checkpoint, config
from slfm_cli.core.checkpoint import CheckpointError
from slfm_cli.core.data import DataError, Normalizer
from slfm_cli.core.methods import build_policy
from slfm_cli.core.safe_pickle import UnsafePickleError
from tasks.avoiding import AvoidingEnv
from tasks.avoiding_data import load_avoiding_demos
from tasks.avoiding_task import AvoidingTask

runner = CliRunner()
TINY_AVOIDING = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
                 "data": {"source": "scripted", "n_demos": 4}, "env": {"backend": "pointmass"}}


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def robot(rows: int = 5, dtype=np.float64, scale: float = 1.0) -> dict:
    des = np.zeros((rows, 3), dtype=dtype)
    des[:, 1] = np.linspace(-0.28, -0.2, rows) * scale
    return {"c_pos": des + 0.001, "des_c_pos": des}


def write_demo(folder, content, name="env_000_00.pkl"):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_bytes(pickle.dumps(content))
    return path


# --- the D3IL loader refuses values that are not real positions on a table -------------------------

BAD_VALUES = {
    "complex": ({"robot": robot(dtype=np.complex128)}, "complex128"),
    "1e300": ({"robot": robot(scale=1e300)}, "magnitude"),
    "beyond 10 m": ({"robot": robot(scale=50.0)}, "magnitude"),
    "bool": ({"robot": {"c_pos": np.ones((5, 3), bool), "des_c_pos": np.ones((5, 3), bool)}}, "dtype bool"),
    "ragged lists": ({"robot": {"c_pos": [[0.0, 0.0, 0.0], [0.0]], "des_c_pos": [[0.0, 0.0, 0.0], [0.0]]}},
                     "not a numeric array"),
}


@pytest.mark.parametrize("case", BAD_VALUES)
def test_loader_refuses_values_that_are_not_table_positions(tmp_path, case):
    content, needle = BAD_VALUES[case]
    path = write_demo(tmp_path, content)
    with pytest.raises(DataError) as e:
        load_avoiding_demos(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and "robot.c_pos" in msg and needle in msg


def test_loader_still_takes_real_integer_and_float32_positions(tmp_path):
    write_demo(tmp_path, {"robot": robot(dtype=np.float32)}, "env_000_00.pkl")
    write_demo(tmp_path, {"robot": {"c_pos": np.zeros((4, 3), np.int64), "des_c_pos": np.ones((4, 3), np.int32)}},
               "env_001_00.pkl")
    demos = load_avoiding_demos(tmp_path)
    assert len(demos) == 2 and all(d.obs.dtype == np.float64 for d in demos)


def test_loader_names_symlink_loops_and_dangling_links(tmp_path):
    loop = tmp_path / "loop"
    loop.mkdir()
    os.symlink(loop / "env_001_00.pkl", loop / "env_000_00.pkl")
    os.symlink(loop / "env_000_00.pkl", loop / "env_001_00.pkl")
    dangling = tmp_path / "dangling"
    dangling.mkdir()
    os.symlink(dangling / "gone.pkl", dangling / "env_000_00.pkl")
    for folder in (loop, dangling):
        with pytest.raises(DataError) as e:
            load_avoiding_demos(folder)
        assert str(folder / "env_000_00.pkl") in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("dim", [-1, -5])
def test_negative_shape_in_a_crafted_pickle_is_refused(tmp_path, dim):
    dims = b"J" + struct.pack("<i", dim) + b"J" + struct.pack("<i", 3)
    path = tmp_path / "env_000_00.pkl"
    path.write_bytes(b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n(" + dims + b"tC\x01b\x87R.")
    with pytest.raises(UnsafePickleError) as e:
        load_avoiding_demos(tmp_path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("case", ["complex", "1e300", "ragged lists"])
def test_cli_train_on_wrong_values_is_one_line_and_writes_nothing(tmp_path, case):
    content, needle = BAD_VALUES[case]
    path = write_demo(tmp_path / "root" / "d3il" / "avoiding" / "data", content)
    out = tmp_path / "run"
    single_error(invoke("train", "--task", "avoiding", "--data", tmp_path / "root", "--out", out,
                        "--set", "model.width=16", "--set", "model.depth=1", "--epochs", "1", "--no-progress"),
                 str(path), needle)
    assert not out.exists() or not any(out.iterdir())


# --- the normaliser refuses data it would turn into nan --------------------------------------------

@pytest.mark.parametrize("values", [[[1e300], [-1e300]], [[1e200], [3e200]], [[np.nan], [0.0]], [[np.inf], [0.0]]])
@pytest.mark.parametrize("enabled", [True, False])
def test_normalizer_refuses_overflowing_or_non_finite_data(values, enabled):
    x = np.array(values, dtype=np.float64)
    if enabled is False and np.isfinite(x).all():
        assert np.isfinite(Normalizer.fit(x, enabled=False).encode(x)).all()  # identity: no overflow to refuse
        return
    with pytest.raises(DataError, match="normaliser") as e:
        Normalizer.fit(x, enabled)
    assert "\n" not in str(e.value)


def test_normalizer_refuses_complex_data():
    with pytest.raises(DataError, match="complex"):
        Normalizer.fit(np.ones((3, 2), np.complex128))


def test_normalizer_keeps_unit_scale_for_constant_dimensions():
    n = Normalizer.fit(np.array([[1.0, 0.0], [1.0, 2.0]]))
    assert n.std.tolist() == [1.0, 1.0] and n.mean.tolist() == [1.0, 1.0]


# --- non-finite weights are refused at load; no MuJoCo log lands in the working folder -------------

@pytest.fixture(scope="module")
def avoiding_ck(tmp_path_factory):
    root = tmp_path_factory.mktemp("avoiding")
    cfg = config.build("avoiding", "slfm", 0, AvoidingTask().defaults(), overrides=TINY_AVOIDING)
    policy = build_policy(cfg, 12, 8)
    checkpoint.save(root, policy, cfg, Normalizer(np.zeros(12), np.ones(12)),
                    Normalizer(np.zeros(8), np.full(8, 0.01)), epoch=1)
    return root


def poisoned(src, dst, value):
    file = src / checkpoint.MODEL_FILE
    from safetensors import safe_open

    with safe_open(str(file), framework="pt") as fh:
        meta = fh.metadata()
    tensors = load_file(str(file))
    name = sorted(k for k, t in tensors.items() if t.is_floating_point())[0]
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = value
    dst.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(dst / checkpoint.MODEL_FILE), metadata=meta)
    return dst, name


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_checkpoint_with_non_finite_weights_is_refused(avoiding_ck, tmp_path, value):
    bad, name = poisoned(avoiding_ck, tmp_path / "bad", value)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(bad)
    msg = str(e.value)
    assert "non-finite weights" in msg and name in msg and "\n" not in msg
    assert json.loads(json.dumps(checkpoint.load(avoiding_ck).meta))  # the clean one still loads


def test_cli_deploy_of_a_nan_checkpoint_is_one_line_without_a_mujoco_log(avoiding_ck, tmp_path, monkeypatch):
    bad, _ = poisoned(avoiding_ck, tmp_path / "bad", float("nan"))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    out = tmp_path / "out"
    single_error(invoke("deploy", "--checkpoint", bad, "--out", out, "--episodes", 2, "--no-progress"),
                 "non-finite weights", str(bad))
    assert not out.exists() or not any(out.iterdir())
    assert not (work / "MUJOCO_LOG.TXT").exists() and not any(work.iterdir())


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_step_to_refuses_non_finite_setpoints_before_the_simulator(tmp_path, monkeypatch, value):
    monkeypatch.chdir(tmp_path)
    env = AvoidingEnv(2)
    before = env.observation().copy()
    setpoints = before[:, :2].copy()
    setpoints[1, 0] = value
    with pytest.raises(ValueError, match="non-finite setpoints") as e:
        env.step_to(setpoints)
    assert isinstance(e.value, DataError)  # the CLI's known errors: one line, not a traceback
    assert np.array_equal(env.observation(), before)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    env.step_to(before[:, :2])  # finite setpoints still step


def test_moving_rows_are_the_live_active_rows_and_only_their_commands_must_be_finite():
    from slfm_cli.core.task_contract import moving_rows

    commands = np.array([[0.0, 1.0], [np.nan, 0.0], [2.0, 2.0], [np.inf, 1.0]])
    done = np.array([False, True, False, False])
    active = np.array([True, True, True, False])
    # the non-finite commands sit in a done row and an inactive one: nothing moves them, nothing refuses
    assert moving_rows(commands, done, active, "targets").tolist() == [0, 2]
    with pytest.raises(DataError, match="^non-finite targets \\(nan or inf\\) reached the environment"):
        moving_rows(commands, done, None, "targets")
