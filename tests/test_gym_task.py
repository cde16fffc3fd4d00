"""The generic gymnasium task (tasks/gym_task.py), its dataset readers (tasks/datasets.py) and the example task
plugin built on it (examples/slfm-forks): readers on tiny written datasets, the batched simulator's
determinism (reruns, batch invariance, snapshot/take/restore by replay), labels stable under replay, and a
tiny policy trained on the plugin's LeRobotDataset, deployed and branched through protocols.rollout."""

from __future__ import annotations

import importlib.util
import json
import tomllib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from slfm_cli.core.config import ConfigError, build
from slfm_cli.core.data import DataError

ROOT = Path(__file__).resolve().parents[1]
FORKS_DIR = ROOT / "examples" / "slfm-forks"
TINY = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
        "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1}}


@pytest.fixture(scope="module", autouse=True)
def forks_importable():
    """The example plugin importable as `pip install -e examples/slfm-forks` (scripts/setup.sh) leaves it."""
    with pytest.MonkeyPatch.context() as mp:
        if importlib.util.find_spec("slfm_forks") is None:
            mp.syspath_prepend(str(FORKS_DIR))
        yield


def forks_task():
    from slfm_forks import ForksTask

    return ForksTask()


def random_actions(n_steps: int, n_rows: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n_steps, n_rows, 2))


# -- the LeRobotDataset reader ------------------------------------------------------------------------

def test_the_shipped_dataset_is_what_its_writer_writes(tmp_path):
    from slfm_forks import dataset_folder, write_dataset

    from tasks.datasets import read_lerobot

    shipped, fresh = read_lerobot(dataset_folder()), read_lerobot(write_dataset(tmp_path / "forks"))
    assert len(shipped) == len(fresh) == 30
    for a, b in zip(shipped, fresh, strict=True):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)


def test_lerobot_episodes_replay_to_their_recorded_states_and_forks():
    from slfm_forks import FORKS, dataset_folder
    from slfm_forks.task import fork_label

    from tasks.datasets import read_lerobot
    from tasks.gym_task import GymSimulator

    episodes = read_lerobot(dataset_folder())
    task = forks_task()
    sim = GymSimulator(task.spec, first_seed=0)  # demo i was recorded from the reset with seed i
    rows = np.arange(6)
    sim.restore(sim.initial_state(rows))
    longest = max(len(episodes[i].actions) for i in rows)
    for t in range(longest):
        actions = np.stack([episodes[i].actions[min(t, len(episodes[i].actions) - 1)] for i in rows])
        sim.step(actions, active=np.array([t < len(episodes[i].actions) for i in rows]))
    state = sim.snapshot()
    for r, i in enumerate(rows):
        steps = len(episodes[i].actions)
        assert state.steps[r] == steps and state.success[r]
        # the dataset stores float32 states
        assert np.array_equal(state.observations[r, :steps].astype(np.float32), episodes[i].obs.astype(np.float32))
    assert task.outcomes(state) == [FORKS[i % 3] for i in rows]
    assert fork_label(state.trajectory(0)) == "left"


def _write_tiny_lerobot(folder: Path, frames: dict, features: dict | None = None, version: str = "v3.0") -> Path:
    (folder / "meta").mkdir(parents=True)
    (folder / "data" / "chunk-000").mkdir(parents=True)
    features = features or {"observation.state": {"dtype": "float32", "shape": [2]},
                            "action": {"dtype": "float32", "shape": [1]}}
    (folder / "meta" / "info.json").write_text(json.dumps({"codebase_version": version, "fps": 10,
                                                           "features": features}))
    pq.write_table(pa.table(frames), folder / "data" / "chunk-000" / "file-000.parquet")
    return folder


def _vectors(rows):
    return pa.array(rows, type=pa.list_(pa.float32(), len(rows[0])))


def test_lerobot_reader_orders_frames_and_groups_episodes(tmp_path):
    from tasks.datasets import read_episodes

    # frames stored out of order, two episodes
    folder = _write_tiny_lerobot(tmp_path / "ds", {
        "observation.state": _vectors([[1, 1], [0, 0], [5, 5], [2, 2]]), "action": _vectors([[1], [0], [5], [2]]),
        "episode_index": pa.array([0, 0, 1, 0]), "frame_index": pa.array([1, 0, 0, 2])})
    episodes = read_episodes(folder)  # detected as LeRobot
    assert [len(e.obs) for e in episodes] == [3, 1]
    assert episodes[0].obs.tolist() == [[0, 0], [1, 1], [2, 2]] and episodes[0].actions.tolist() == [[0], [1], [2]]
    assert episodes[1].obs.tolist() == [[5, 5]]


@pytest.mark.parametrize("case, message", [
    ("gap", "frame_index values other than 0..1"), ("nan", "non-finite"), ("width", "vectors of length"),
    ("version", "codebase_version v1.6"), ("feature", "no feature 'observation.state'"),
    ("no info", "neither a LeRobotDataset")])
def test_lerobot_reader_refuses_malformed_datasets(tmp_path, case, message):
    from tasks.datasets import read_episodes

    obs = [[0, 0], [1, float("nan") if case == "nan" else 1]]
    frames = {"observation.state": _vectors(obs), "action": _vectors([[0], [1]]),
              "episode_index": pa.array([0, 0]), "frame_index": pa.array([0, 2 if case == "gap" else 1])}
    if case == "width":
        frames["observation.state"] = _vectors([[0, 0, 0], [1, 1, 1]])
    features = {"action": {"dtype": "float32", "shape": [1]}} if case == "feature" else None
    folder = _write_tiny_lerobot(tmp_path / "ds", frames, features, "v1.6" if case == "version" else "v3.0")
    if case == "no info":
        (folder / "meta" / "info.json").unlink()
    with pytest.raises(DataError, match=message):
        read_episodes(folder)


def test_minari_reader_reads_what_the_data_collector_recorded(tmp_path, monkeypatch):
    import gymnasium as gym
    from slfm_forks.demos import demo

    minari = pytest.importorskip("minari", reason="the kitchen extra (minari) is not installed")

    from tasks.datasets import read_episodes

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = minari.DataCollector(gym.make("slfm_forks:Forks-v0"), data_format="hdf5")
    recorded = []
    for i in range(3):
        obs, actions = demo(i)
        env.reset(seed=i)
        for a in actions:
            env.step(a)
        recorded.append((obs, actions))
    env.create_dataset(dataset_id="slfm-test/forks-v0", algorithm_name="scripted", author="slfm tests",
                       author_email="none", code_permalink="tests/test_gym_task.py", eval_env="Forks-v0",
                       description="three scripted Forks demos")
    env.close()
    episodes = read_episodes(tmp_path / "minari" / "slfm-test" / "forks-v0")  # detected as Minari
    assert len(episodes) == 3
    for e, (obs, actions) in zip(episodes, recorded, strict=True):
        assert np.array_equal(e.obs, obs[:-1]) and np.array_equal(e.actions, actions)


def test_minari_reader_refuses_a_folder_without_a_dataset(tmp_path):
    from tasks.datasets import read_minari

    (tmp_path / "data").mkdir()
    with pytest.raises(DataError, match="not a Minari dataset"):
        read_minari(tmp_path)


# -- the batched simulator ------------------------------------------------------------------------------

def run(sim, episodes, actions):
    sim.restore(sim.initial_state(np.asarray(episodes)))
    frames = [sim.observation()]
    for a in actions:
        frames.append(sim.step(a).obs)
    return np.stack(frames), sim.snapshot()


def test_reruns_are_bit_identical_and_an_episode_alone_equals_itself_in_a_batch():
    from tasks.gym_task import GymSimulator

    spec = forks_task().spec
    actions = random_actions(40, 3)
    a, state_a = run(GymSimulator(spec), [0, 1, 2], actions)
    b, state_b = run(GymSimulator(spec), [0, 1, 2], actions)
    alone, state_alone = run(GymSimulator(spec), [2], actions[:, 2:3])
    assert np.array_equal(a, b) and np.array_equal(state_a.observations, state_b.observations)
    assert np.array_equal(a[:, 2], alone[:, 0]) and state_a.steps[2] == state_alone.steps[0]
    assert len(np.unique(a[0, :, 0])) == 3  # the resets differ


def test_snapshot_take_restore_continue_bit_for_bit():
    from tasks.gym_task import GymSimulator

    spec = forks_task().spec
    actions = random_actions(30, 3, seed=1)
    sim = GymSimulator(spec)
    sim.restore(sim.initial_state(np.arange(3)))
    for a in actions[:15]:
        sim.step(a)
    middle = sim.snapshot()
    for a in actions[15:]:
        sim.step(a)
    end = sim.snapshot()
    # rows copied in another order, one twice, continued on a fresh simulator (which replays them)
    copy = GymSimulator(spec)
    copy.restore(middle.take([2, 0, 0]))
    for a in actions[15:]:
        copy.step(a[[2, 0, 0]])
    assert copy.replayed_steps == 3 * 15
    assert np.array_equal(copy.snapshot().observations, end.take([2, 0, 0]).observations)
    # restoring the simulator's own state continues its live envs (no replay)
    sim.restore(end)
    assert sim.replayed_steps == 0
    again = GymSimulator(spec)
    again.restore(end.take([1]))
    assert forks_task().outcomes(again.snapshot()) == forks_task().outcomes(end.take([1]))


def test_inactive_rows_neither_move_nor_count_a_step():
    from tasks.gym_task import GymSimulator

    sim = GymSimulator(forks_task().spec)
    sim.restore(sim.initial_state(np.arange(2)))
    before = sim.observation()
    sim.step(np.ones((2, 2)), active=np.array([True, False]))
    assert sim.steps().tolist() == [1, 0] and np.array_equal(sim.observation()[1], before[1])
    with pytest.raises(DataError, match="non-finite"):
        sim.step(np.full((2, 2), np.nan))


# -- the task through the run config's [gym] section ------------------------------------------------------

def gym_config(**gym):
    from slfm_forks import dataset_folder

    section = {"env_id": "slfm_forks:Forks-v0", "dataset": str(dataset_folder()),
               "labeller": "slfm_forks:fork_label", **gym}
    return build("gym", "fm", 0, {}, overrides={**TINY, "gym": section})


def test_the_generic_task_is_configured_by_the_gym_section():
    from tasks.gym_task import DEFAULT_FIRST_SEED, GymTask

    task, cfg = GymTask(), gym_config()
    data = task.dataset(task.resolve(cfg, None), None)
    assert (task.obs_dim, task.act_dim) == (4, 2) and data.obs.shape[1] == 4
    with task.evaluation(cfg, {}, None) as evaluation:
        sim = evaluation.make()
        state = sim.initial_state(np.arange(2))
        assert state.reset_seed.tolist() == [DEFAULT_FIRST_SEED, DEFAULT_FIRST_SEED + 1]
        assert evaluation.horizon == 80 and evaluation.columns == {"backend": "slfm_forks:Forks-v0"}
        assert task.outcomes(state) == ["none", "none"]
    with pytest.raises(ConfigError, match="--backend: not options of task 'gym'"):
        task.evaluation(cfg, {"backend": "d3il"}, None)


@pytest.mark.parametrize("gym, error, message", [
    ({"labeller": "slfm_forks:no_such"}, ConfigError, "has no 'no_such'"),
    ({"labeller": "fork_label"}, ConfigError, "module:function"),
    ({"env_id": "NoSuchEnv-v0"}, ConfigError, "NoSuchEnv-v0"),
    ({"dataset": "/nonexistent/forks"}, DataError, "dataset folder not found")])
def test_bad_gym_sections_are_one_clear_error(gym, error, message):
    from tasks.gym_task import GymTask

    with pytest.raises(error, match=message):
        task = GymTask()
        task.dataset(task.resolve(gym_config(**gym), None), None)


def test_a_labeller_must_return_a_short_label():
    from tasks.gym_task import GymTask

    task = GymTask()
    with task.evaluation(gym_config(labeller="builtins:id"), {}, None) as evaluation:
        state = evaluation.make().initial_state(np.arange(1))
        with pytest.raises(DataError, match=r"labeller builtins:id returned \d+: a non-empty one-line string"):
            task.outcomes(state)
    with task.evaluation(gym_config(labeller="builtins:len"), {}, None) as evaluation:
        state = evaluation.make().initial_state(np.arange(1))
        with pytest.raises(DataError, match="labeller builtins:len failed on an episode .TypeError"):
            task.outcomes(state)


def test_an_unconfigured_generic_task_says_what_it_needs():
    from tasks.gym_task import GymTask

    with pytest.raises(ConfigError, match="needs gym.env_id, gym.dataset, gym.labeller"):
        GymTask().resolve(build("gym", "fm", 0, {}), None)


# -- the example plugin -----------------------------------------------------------------------------------

def test_the_plugin_declares_its_task_as_an_entry_point():
    from slfm_forks import ForksTask

    declared = tomllib.loads((FORKS_DIR / "pyproject.toml").read_text())["project"]["entry-points"]["slfm.tasks"]
    module, _, name = declared["forks"].partition(":")
    assert getattr(importlib.import_module(module), name) is ForksTask


def test_the_before_fork_rule():
    from types import SimpleNamespace

    task = forks_task()
    rule, = task.protocol({"near": 0.2}).rules
    history = np.zeros((4, 2, 4))
    history[:, -1, 1] = [0.1, 0.4, 0.57, 0.7]  # far below, in the band, at the face, beyond the wall
    state = SimpleNamespace(history=history)
    assert rule.at(state).tolist() == [False, True, True, False]
    assert rule.possible(state).tolist() == [True, True, True, False]
    with pytest.raises(ConfigError, match="--near must lie"):
        task.protocol({"near": -1.0})
    with pytest.raises(ConfigError, match="--depths: not options of task 'forks'"):
        task.protocol({"depths": [0]})


def test_a_tiny_policy_trains_deploys_and_branches_on_forks(tmp_path):
    from protocols.rollout import CallLog, Intervention, Rollouts
    from slfm_cli.core import checkpoint
    from slfm_cli.core.train import train

    task = forks_task()
    cfg = task.resolve(build("forks", "slfm", 0, task.defaults(), overrides=TINY), None)
    train(cfg, task.dataset(cfg, None), tmp_path / "run", progress=False)
    ck = checkpoint.load(tmp_path / "run", expect_task="forks")
    with task.evaluation(cfg, {}, None) as evaluation:
        runner = Rollouts(ck, 0, evaluation.make())
        calls = CallLog()
        final = runner.run(runner.initial(np.arange(4)), calls_log=calls)
        columns = task.episode_columns(final.env, np.arange(4), evaluation)
        assert set(columns["fork"]) <= set(task.outcome_labels)
        assert (final.env.steps <= evaluation.horizon).all() and final.env.done.all()
        # the deployment again, episode 3 alone: the same rows
        alone = runner.run(runner.initial(np.array([3])))
        assert np.array_equal(alone.env.observations[0], final.env.observations[3])
        # a matched state: the first call of episode 0 in the before-fork band, branched into handles 0 and 1
        # and an exact control (handle 0 again)
        rule, = task.protocol({}).rules
        state = runner.initial(np.array([0]))
        for call in range(1, 40):
            state = runner.run(state, stop_at_call=np.array([call]))
            if rule.at(state)[0] or not runner.env.live()[0]:
                break
        assert rule.at(state)[0], "episode 0 never made a call in the before-fork band"
        branches = type(state).concatenate([state.take([0]), state.take([0]), state.take([0])])
        forced = Intervention(first_call=np.full(3, state.calls[0]), window=3, handle=np.array([0, 1, 0]),
                              noise_branch=np.zeros(3, dtype=np.int64))
        out = runner.run(branches, intervention=forced)
        assert np.array_equal(out.env.observations[0], out.env.observations[2])  # the exact control
        labels = task.outcomes(out.env)
        assert labels[0] == labels[2]
        # the labels survive a replay of the branches' actions from their reset
        replayed = evaluation.make()
        replayed.restore(out.env)
        assert task.outcomes(replayed.snapshot()) == labels and replayed.replayed_steps > 0
