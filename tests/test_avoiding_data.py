import pickle

import numpy as np
import pytest

from tasks.avoiding import N_ROUTES, SUCCESS_Y, label_route, route_entropy
from tasks.avoiding_data import (
    DataError,
    demo_statistics,
    load_avoiding_demos,
    resimulate_demos,
    route_digits,
    scripted_demos,
)
from tasks.data_root import avoiding_data_dir

REAL_DIR = avoiding_data_dir()


@pytest.fixture(scope="module")
def real_demos():
    if not REAL_DIR.is_dir():
        pytest.skip(f"D3IL data not found at {REAL_DIR}")
    return load_avoiding_demos(REAL_DIR)


@pytest.fixture(scope="module")
def scripted():
    return scripted_demos(48, seed=3)


def _robot(rows=5):
    des = np.zeros((rows, 3))
    des[:, 1] = np.linspace(-0.28, -0.2, rows)
    return {"c_pos": des + 0.001, "des_c_pos": des, "time_stamp": np.arange(rows) * 0.035}


def _write(folder, name, robot):
    folder.mkdir(exist_ok=True)
    (folder / name).write_bytes(pickle.dumps({"robot": robot}))


def test_pairs_follow_d3il_convention(tmp_path):
    robot = _robot(6)
    _write(tmp_path, "env_000_00.pkl", robot)
    (demo,) = load_avoiding_demos(tmp_path)
    assert demo.name == "env_000_00" and len(demo) == 5
    np.testing.assert_array_equal(demo.obs[:, :2], robot["des_c_pos"][:-1, :2])
    np.testing.assert_array_equal(demo.obs[:, 2:], robot["c_pos"][:-1, :2])
    np.testing.assert_array_equal(demo.actions, np.diff(robot["des_c_pos"][:, :2], axis=0))
    assert demo.positions.shape == (6, 2) and demo.obs.dtype == np.float64


def test_missing_directory_and_empty_directory(tmp_path):
    with pytest.raises(DataError, match="not found"):
        load_avoiding_demos(tmp_path / "nowhere")
    with pytest.raises(DataError, match="no env_"):
        load_avoiding_demos(tmp_path)


def test_missing_key_names_file_and_key(tmp_path):
    robot = _robot()
    del robot["des_c_pos"]
    _write(tmp_path, "env_001_00.pkl", robot)
    with pytest.raises(DataError, match=r"env_001_00\.pkl.*des_c_pos"):
        load_avoiding_demos(tmp_path)


def test_non_finite_values_name_file(tmp_path):
    robot = _robot()
    robot["c_pos"][2, 0] = np.nan
    _write(tmp_path, "env_002_00.pkl", robot)
    with pytest.raises(DataError, match=r"env_002_00\.pkl.*non-finite"):
        load_avoiding_demos(tmp_path)


@pytest.mark.parametrize(
    "change",
    [
        lambda r: r.update(c_pos=r["c_pos"][:, :2]),
        lambda r: r.update(c_pos=r["c_pos"][:-1]),
        lambda r: r.update(des_c_pos=r["des_c_pos"][:1]),
        lambda r: r.update(des_c_pos=r["des_c_pos"].ravel()),
    ],
)
def test_wrong_shapes_are_refused(tmp_path, change):
    robot = _robot()
    change(robot)
    _write(tmp_path, "env_003_00.pkl", robot)
    with pytest.raises(DataError, match=r"env_003_00\.pkl"):
        load_avoiding_demos(tmp_path)


def test_real_data_counts_routes_and_entropy(real_demos):
    assert len(real_demos) == 96
    assert sum(len(d) for d in real_demos) == 7305
    routes = [label_route(d.positions) for d in real_demos]
    assert len(set(routes)) == N_ROUTES
    assert round(route_entropy(routes, [True] * len(routes)), 3) == 0.999


def test_real_data_resimulation(real_demos):
    replayed = resimulate_demos(real_demos)
    for original, replay in zip(real_demos, replayed, strict=True):
        np.testing.assert_array_equal(replay.obs[:, :2], original.obs[:, :2])
        np.testing.assert_array_equal(replay.actions, original.actions)
        assert replay.positions.shape == original.positions.shape
    collided = sum(d.replay_collided for d in replayed)
    # Operators grazed obstacles relying on the Panda's lag; the PD model lags a little less.
    assert 3 <= collided <= 10
    # Lag is reproduced to centimetres, so the replayed positions keep the recorded routes.
    assert [label_route(d.positions) for d in replayed] == [label_route(d.positions) for d in real_demos]


def test_scripted_demos_cover_all_routes_and_succeed(scripted):
    routes = [label_route(d.positions) for d in scripted]
    assert routes == ["".join(map(str, route_digits(i % 24))) for i in range(48)]
    assert all(d.positions[-1, 1] > SUCCESS_Y for d in scripted)
    assert all(d.obs.shape == (len(d), 4) and d.actions.shape == (len(d), 2) for d in scripted)
    # An independent replay of the commands touches nothing and reproduces the positions.
    replayed = resimulate_demos(scripted)
    assert not any(d.replay_collided for d in replayed)
    for demo, replay in zip(scripted, replayed, strict=True):
        np.testing.assert_array_equal(replay.positions, demo.positions)


def test_scripted_demos_are_deterministic_per_seed(scripted):
    again = scripted_demos(48, seed=3)
    for a, b in zip(scripted, again, strict=True):
        assert a.name == b.name
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)
    other = scripted_demos(24, seed=4)
    assert not np.array_equal(other[0].actions, scripted[0].actions)


def test_scripted_demos_look_like_real_ones(scripted):
    stats = demo_statistics(scripted)
    assert 55 <= stats["length_mean"] <= 85
    assert 0.009 <= stats["moving_step_norm_mean"] <= 0.016
