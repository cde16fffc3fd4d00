"""Damaged or hostile data files are refused with one clear error, fast and before allocating.

The PushT zarr store (tasks/pusht_data.py), D3IL's model files (tasks/avoiding_d3il.py) and
replay's setpoint tables (tasks/avoiding_replay.py). Damaged stores are small copies of the real one
under tmp_path; sparse files and device links cost no memory unless a loader reads them whole.
"""

from __future__ import annotations

import gc
import json
import logging
import os
import shutil

import numpy as np
import pandas as pd
import pytest
from blocking import in_thread
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.data import DataError
from tasks.avoiding_d3il import MAX_MODEL_FILE_BYTES, MODEL_FILES, ModelFilesError, read_model_files
from tasks.data_root import d3il_models_dir
from tasks.pusht_data import STORE, load_pusht_demos, pusht_store

runner = CliRunner()
REAL_STORE = pusht_store()
MODELS = d3il_models_dir()
needs_store = pytest.mark.skipif(not REAL_STORE.is_dir(), reason=f"PushT store not found at {REAL_STORE}")
needs_models = pytest.mark.skipif(not MODELS.is_dir(), reason=f"D3IL model files not found at {MODELS}")
needs_fifo = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
SPARSE_BYTES = 256 * 2**20  # far above every bound here, yet small enough if a regression reads it


def _refused_without_blocking(fn, fifo, error_type):
    blocked, box = in_thread(fn)
    if blocked:  # release the reader so the thread ends, then fail
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail(f"reading the FIFO {fifo} blocked")
    assert isinstance(box.get("error"), error_type), box
    return str(box["error"])


def _sparse(path, size):
    path.unlink(missing_ok=True)
    with open(path, "wb") as fh:
        fh.truncate(size)


# -- PushT zarr store ------------------------------------------------------------------------
@pytest.fixture
def store_root(tmp_path):
    """A data root holding a writable copy of the real PushT store."""
    if not REAL_STORE.is_dir():
        pytest.skip(f"PushT store not found at {REAL_STORE}")
    root = tmp_path / "data"
    shutil.copytree(REAL_STORE, root / STORE)
    for folder, _, files in os.walk(root):
        os.chmod(folder, 0o755)
        for name in files:
            os.chmod(os.path.join(folder, name), 0o644)
    return root


def _train(root, tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "--task", "pusht", "--data", str(root), "--epochs", "1",
                                 "--out", str(out), "--no-progress"])
    assert not (out / "model.safetensors").exists()
    return result


def _edit_zarray(store, name, **changes):
    path = store / name / ".zarray"
    meta = json.loads(path.read_text())
    meta.update(changes)
    path.write_text(json.dumps(meta))


@needs_store
def test_the_real_store_loads_as_zarr_reads_it():
    import zarr

    group = zarr.open_group(str(REAL_STORE), mode="r")
    state, action, keypoint, ends = (np.asarray(group[k][...]) for k in ("data/state", "data/action",
                                                                           "data/keypoint", "meta/episode_ends"))
    demos = load_pusht_demos(REAL_STORE)
    assert [len(d) for d in demos] == np.diff(ends, prepend=0).tolist()
    assert [d.reset_seed for d in demos] == list(range(len(ends)))
    for got, want in ((np.concatenate([d.states for d in demos]), state),
                      (np.concatenate([d.actions for d in demos]), action),
                      (np.concatenate([d.obs for d in demos]),
                       np.concatenate([keypoint.reshape(len(keypoint), -1), state[:, :2]], axis=1))):
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, want.astype(np.float64))


@pytest.mark.parametrize("damage, needle", [("deleted", "is missing"), ("directory", "is not a regular file")])
def test_a_missing_chunk_is_an_error_naming_array_and_chunk(store_root, tmp_path, damage, needle):
    chunk = store_root / STORE / "data/state/0.0"
    chunk.unlink()
    if damage == "directory":
        chunk.mkdir()
    single_error(_train(store_root, tmp_path), "chunk '0.0' of 'data/state'", needle)


@needs_fifo
@pytest.mark.parametrize("name", ["data/state/0.0", "data/state/.zarray"])
def test_a_fifo_in_the_store_is_refused_without_blocking(store_root, name):
    fifo = store_root / STORE / name
    fifo.unlink()
    os.mkfifo(fifo)
    message = _refused_without_blocking(lambda: load_pusht_demos(store_root / STORE), fifo, DataError)
    assert "not a regular file" in message and str(fifo) in message


@pytest.mark.parametrize("name, device", [("data/state/0.0", "/dev/zero"), ("data/state/0.0", "/dev/urandom"),
                                          ("data/state/.zarray", "/dev/zero")])
def test_a_device_link_in_the_store_is_refused_before_reading(store_root, name, device):
    if not os.path.exists(device):
        pytest.skip(f"no {device}")
    link = store_root / STORE / name
    link.unlink()
    link.symlink_to(device)
    blocked, box = in_thread(lambda: load_pusht_demos(store_root / STORE))
    assert not blocked, f"reading {device} did not stop"
    assert isinstance(box.get("error"), DataError), box
    assert "not a regular file" in str(box["error"]) and str(link) in str(box["error"])


@pytest.mark.parametrize("rows", [100_000_000, 300_000_000])
def test_a_huge_declared_shape_is_refused_before_allocating(store_root, rows):
    _edit_zarray(store_root / STORE, "data/state", shape=[rows, 5], chunks=[rows, 5])
    with pytest.raises(DataError, match=f"'data/state' has {rows:,} rows, more than the 1,000,000"):
        load_pusht_demos(store_root / STORE)


def test_shapes_are_checked_against_the_episode_ends_before_any_data_chunk_is_read(store_root):
    store = store_root / STORE
    for name, tail in (("data/state", [5]), ("data/action", [2]), ("data/keypoint", [9, 2])):
        _edit_zarray(store, name, shape=[30_000, *tail])  # consistent with each other, not with the ends
        for chunk in (store / name).glob("[0-9]*"):
            chunk.write_bytes(b"")  # reading any data chunk would report a damaged chunk instead
    with pytest.raises(DataError, match="must increase strictly and end at the frame count 30000"):
        load_pusht_demos(store)


def test_an_oversized_sparse_chunk_is_refused_before_reading(store_root):
    chunk = store_root / STORE / "data/state/0.0"
    _sparse(chunk, SPARSE_BYTES)
    with pytest.raises(DataError, match=f"chunk '0.0' of 'data/state' is {SPARSE_BYTES:,} bytes, more than"):
        load_pusht_demos(store_root / STORE)


@pytest.mark.parametrize("damage, needles", [
    ("zarray-not-json", ("the metadata of 'data/state' is not JSON",)),
    ("object-dtype", ("'data/state' has dtype '|O'",)),
    ("empty-chunk", ("chunk '0.0' of 'data/state'", "0 bytes, too few for a blosc chunk")),
    ("garbage-chunk", ("chunk '0.0' of 'data/state'", "blosc header")),
])
def test_a_damaged_store_gives_one_error_line_and_nothing_else(store_root, tmp_path, caplog, damage, needles):
    store = store_root / STORE
    if damage == "zarray-not-json":
        (store / "data/state/.zarray").write_text("{not json")
    elif damage == "object-dtype":
        _edit_zarray(store, "data/state", dtype="|O")
    else:
        (store / "data/state/0.0").write_bytes(b"" if damage == "empty-chunk" else os.urandom(2054))
    with caplog.at_level(logging.DEBUG, logger="asyncio"):
        single_error(_train(store_root, tmp_path), *needles)
        gc.collect()  # asyncio logs a failed task that nobody awaited when the task is collected
    assert not [r for r in caplog.records if r.name == "asyncio"], caplog.text


# -- replay setpoint tables ------------------------------------------------------------------
def _setpoints(tmp_path, **columns):
    t = np.arange(20)
    table = {"episode": np.repeat([0.0, 1.0, 2.0], 20), "step": np.tile(t, 3),
             "des_x": np.full(60, 0.525), "des_y": np.tile(-0.28 + 0.01 * t, 3)}
    table.update(columns)
    path = tmp_path / "sp.parquet"
    pd.DataFrame(table).to_parquet(path)
    return path


def _replay(path, tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(app, ["replay", "--setpoints", str(path), "--backend", "pointmass", "--out", str(out)])
    assert result.exit_code == 0 or not (out.exists() and any(out.glob("*.parquet")))
    return result


def test_setpoints_with_null_episode_ids_are_refused_not_dropped(tmp_path):
    episode = np.repeat([0.0, 1.0, 2.0], 20)
    episode[20:] = np.nan  # 40 rows without an episode
    single_error(_replay(_setpoints(tmp_path, episode=episode), tmp_path), "column 'episode' has 40 missing")


@pytest.mark.parametrize("column, values, needle", [
    ("episode", np.repeat(["a", "b", "c"], 20), "column 'episode' must hold integers"),
    ("episode", np.repeat([0.5, 1.0, 2.0], 20), "column 'episode' must hold integers"),
    ("des_x", [[0.525, 0.0]] * 60, "column 'des_x' must hold numbers"),
    ("step", np.tile(np.arange(20.0), 3) + np.r_[np.zeros(59), np.nan], "column 'step' has 1 missing"),
])
def test_setpoints_of_the_wrong_type_give_one_error_line(tmp_path, column, values, needle):
    single_error(_replay(_setpoints(tmp_path, **{column: values}), tmp_path), needle)


def test_setpoints_with_whole_float_ids_still_replay(tmp_path):
    result = _replay(_setpoints(tmp_path), tmp_path)  # a float column of whole numbers, as null-free writers do
    assert result.exit_code == 0, result.output
    assert "replayed 3 sequences" in result.output


# -- D3IL model files --------------------------------------------------------------------------
@pytest.fixture
def models(tmp_path):
    """A models folder whose entries link to the released files (one can then be replaced)."""
    if not MODELS.is_dir():
        pytest.skip(f"D3IL model files not found at {MODELS}")
    copy = tmp_path / "data" / "d3il" / "models"
    for rel in MODEL_FILES:
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        (copy / rel).symlink_to(MODELS / rel)
    return copy


def test_an_oversized_sparse_model_file_is_refused_before_reading(models):
    target = models / "mj/robot/assets/link1v.stl"
    target.unlink()
    _sparse(target, SPARSE_BYTES)
    assert SPARSE_BYTES > MAX_MODEL_FILE_BYTES
    with pytest.raises(ModelFilesError, match="is too large") as e:
        read_model_files(models)
    assert str(target) in str(e.value) and "missing" not in str(e.value)


@needs_fifo
def test_a_fifo_model_file_is_refused_as_not_a_regular_file(models):
    fifo = models / "mj/surroundings/base.xml"
    fifo.unlink()
    os.mkfifo(fifo)
    message = _refused_without_blocking(lambda: read_model_files(models), fifo, ModelFilesError)
    assert "not a regular file" in message and "missing" not in message


def test_a_device_link_model_file_is_refused_as_not_a_regular_file(models, tmp_path):
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    link = models / "mj/robot/assets/link0v.stl"
    link.unlink()
    link.symlink_to("/dev/zero")
    result = runner.invoke(app, ["replay", "--demos", "--backend", "d3il", "--data", str(tmp_path / "data"),
                                 "--out", str(tmp_path / "out")])
    single_error(result, "link0v.stl is not a regular file")


def test_a_missing_model_file_is_still_reported_missing(models):
    (models / "mj/robot/assets/handv.stl").unlink()
    with pytest.raises(ModelFilesError, match="D3IL model file missing: .*handv.stl"):
        read_model_files(models)
    assert read_model_files(MODELS).keys() == MODEL_FILES.keys()


def test_a_setpoint_that_makes_the_simulator_unstable_is_a_failure_marked_unstable(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # where MuJoCo would write MUJOCO_LOG.TXT
    des_x = np.full(60, 0.525)
    des_x[20:23] = 1e9  # episode 1, steps 0-2
    out = tmp_path / "out"
    result = runner.invoke(app, ["replay", "--setpoints", str(_setpoints(tmp_path, des_x=des_x)), "--backend",
                                 "pointmass", "--out", str(out)])
    assert result.exit_code == 0, result.output
    episodes = pd.read_parquet(next(out.glob("replay_episodes-*.parquet")))
    steps = pd.read_parquet(next(out.glob("replay_steps-*.parquet")))
    assert episodes.unstable.tolist() == [False, True, False]
    bad = episodes.iloc[1]
    assert bad.done and not bad.success and not bad.collision and bad.steps == 1
    ended = steps[steps.episode == 1]
    assert len(ended) == 1 and abs(ended.obs_x.iloc[0] - 0.52) < 0.01  # its last position, not a reset (0, 0)
    assert "unstable 1" in result.output
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and "WARNING" not in result.output  # MuJoCo's own warning
