"""D4RL Kitchen (tasks/kitchen*.py) on FrankaKitchen-v1: the mujoco 4 joint fix, the batched simulator's
determinism (reruns, batch invariance, snapshot/take/restore bit for bit without replay), the outcome label
and the env's own bookkeeping, the Minari reader on a dataset the tests record with Minari's DataCollector,
a tiny policy trained on it and deployed for 500 steps and branched through protocols.rollout, the decision
rules, and the report's completion summary and handle/subtask heat map on planted tables."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("gymnasium_robotics", reason="the kitchen extra is not installed: pip install -e '.[kitchen]'")

from kitchen_dataset import DATASET_ID, record_kitchen_dataset  # noqa: E402

from slfm_cli.core.config import ConfigError, build  # noqa: E402
from slfm_cli.core.data import DataError  # noqa: E402
from tasks.kitchen import (  # noqa: E402
    NOT_DONE,
    SUBTASKS,
    KitchenSimulator,
    completion_order,
    subtask_column,
)

TINY = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
        "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1}}


@pytest.fixture(scope="module")
def kitchen_root(tmp_path_factory):
    """A data root holding the test-recorded Minari dataset (two scripted demos, one of each order)."""
    root = tmp_path_factory.mktemp("kitchen")
    orders = record_kitchen_dataset(root, n_demos=2)
    assert orders == ["light switch>slide cabinet", "slide cabinet>light switch"]
    return root


def random_actions(n_steps: int, n_rows: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n_steps, n_rows, 9))


def run(sim, episodes, actions):
    sim.restore(sim.initial_state(np.asarray(episodes)))
    frames = [sim.observation()]
    for a in actions:
        frames.append(sim.step(a).obs)
    return np.stack(frames), sim.snapshot()


# -- the env under mujoco 4 ---------------------------------------------------------------------------------

def test_the_joint_fix_reads_every_kitchen_joint_as_mujoco_lays_it_out():
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    from tasks.kitchen import ensure_joint_access, joint_access_broken, make_kitchen_env

    ensure_joint_access()
    assert not joint_access_broken()
    env = make_kitchen_env()
    env.reset(seed=3)
    m, d = env.model, env.data
    for j in range(m.njnt):
        width = {mujoco.mjtJoint.mjJNT_FREE: 7, mujoco.mjtJoint.mjJNT_BALL: 4}.get(int(m.jnt_type[j]), 1)
        start = m.jnt_qposadr[j]
        assert np.array_equal(mujoco_utils.get_joint_qpos(m, d, m.joint(j).name), d.qpos[start:start + width])
    assert len(mujoco_utils.get_joint_qpos(m, d, "kettle")) == 7
    env.close()


def test_completion_order_lists_subtasks_by_step_and_ties_in_the_envs_order():
    steps = np.full(len(SUBTASKS), NOT_DONE)
    assert completion_order(steps) == "none"
    steps[SUBTASKS.index("microwave")], steps[SUBTASKS.index("kettle")] = 9, 4
    steps[SUBTASKS.index("light switch")] = 9
    assert completion_order(steps) == "kettle>light switch>microwave"
    assert subtask_column("bottom burner") == "done_step_bottom_burner"


# -- the batched simulator ------------------------------------------------------------------------------

def test_reruns_are_bit_identical_and_an_episode_alone_equals_itself_in_a_batch():
    actions = random_actions(25, 3)
    a, state_a = run(KitchenSimulator(), [0, 1, 2], actions)
    b, state_b = run(KitchenSimulator(), [0, 1, 2], actions)
    alone, state_alone = run(KitchenSimulator(), [2], actions[:, 2:3])
    assert np.array_equal(a, b) and np.array_equal(state_a.physics, state_b.physics)
    assert np.array_equal(a[:, 2], alone[:, 0]) and np.array_equal(state_a.physics[2], state_alone.physics[0])
    assert not np.array_equal(a[0, 0], a[0, 1])  # the resets' observation noise differs by seed


def test_snapshot_take_restore_continue_bit_for_bit_on_any_env_of_the_pool():
    actions = random_actions(30, 3, seed=1)
    sim = KitchenSimulator()
    sim.restore(sim.initial_state(np.arange(3)))
    for a in actions[:15]:
        sim.step(a)
    middle = sim.snapshot()
    for a in actions[15:]:
        sim.step(a)
    end = sim.snapshot()
    copy = KitchenSimulator()  # fresh envs, rows reordered and one repeated: no replay, MuJoCo's state itself
    copy.restore(middle.take([2, 0, 0]))
    for a in actions[15:]:
        copy.step(a[[2, 0, 0]])
    got, want = copy.snapshot(), end.take([2, 0, 0])
    for name in ("physics", "obs", "last_robot_qpos", "noise_rng", "completed_step", "steps"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name


def test_making_initial_states_leaves_the_running_batch_alone():
    actions = random_actions(10, 2, seed=2)
    sim = KitchenSimulator()
    sim.restore(sim.initial_state(np.arange(2)))
    for t, a in enumerate(actions):
        if t == 5:
            fresh = sim.initial_state(np.array([7, 8]))
        sim.step(a)
    _, alone = run(KitchenSimulator(), [0, 1], actions)
    assert np.array_equal(sim.snapshot().physics, alone.physics)
    assert fresh.reset_seed.tolist() == [7, 8] and fresh.steps.tolist() == [0, 0]


def test_inactive_rows_neither_move_nor_count_a_step_and_the_horizon_ends_episodes():
    sim = KitchenSimulator(max_steps=3)
    sim.restore(sim.initial_state(np.arange(2)))
    before = sim.observation()
    sim.step(np.ones((2, 9)), active=np.array([True, False]))
    assert sim.steps().tolist() == [1, 0] and np.array_equal(sim.observation()[1], before[1])
    for _ in range(3):
        sim.step(np.zeros((2, 9)))
    assert sim.steps().tolist() == [3, 3] and not sim.live().any()
    fresh = KitchenSimulator()
    fresh.restore(fresh.initial_state(np.arange(1)))
    with pytest.raises(DataError, match="non-finite"):
        fresh.step(np.full((1, 9), np.nan))


def test_scripted_demos_complete_their_order_and_a_restored_env_keeps_the_bookkeeping():
    from tasks.kitchen_data import scripted_kitchen_demos

    demos = scripted_kitchen_demos(1, 0)  # demo 0: light switch, then slide cabinet
    sim = KitchenSimulator(first_seed=0, max_steps=10_000)
    _, state = run(sim, [0], demos[0].actions[:, None, :])
    assert state.orders() == ["light switch>slide cabinet"]
    assert state.completed.tolist() == [2] and state.four_target.tolist() == [1] and not state.success[0]
    fresh = KitchenSimulator()
    fresh.restore(state)
    env = fresh.env(0)
    assert env.episode_task_completions == ["light switch", "slide cabinet"]
    assert env.tasks_to_complete == set(SUBTASKS) - {"light switch", "slide cabinet"}


# -- the data ---------------------------------------------------------------------------------------

def test_the_minari_reader_gives_exactly_what_the_demonstrator_did(kitchen_root):
    from tasks.kitchen_data import load_kitchen_demos, scripted_kitchen_demos

    read = load_kitchen_demos(DATASET_ID, kitchen_root)
    made = scripted_kitchen_demos(2, 0)
    assert len(read) == 2
    for a, b in zip(read, made, strict=True):
        assert a.obs.shape[1] == 59 and a.actions.shape[1] == 9
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)


def test_a_missing_dataset_says_how_to_get_it(tmp_path, monkeypatch):
    from tasks.kitchen_data import find_dataset

    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    with pytest.raises(DataError, match=r"D4RL/kitchen/mixed-v2 not found .* minari download D4RL/kitchen/mixed-v2"):
        find_dataset("D4RL/kitchen/mixed-v2", tmp_path)


def test_minari_datasets_path_is_searched_after_the_data_root(kitchen_root, tmp_path, monkeypatch):
    from tasks.kitchen_data import find_dataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(kitchen_root / "minari"))
    assert find_dataset(DATASET_ID, tmp_path) == kitchen_root / "minari" / DATASET_ID


@pytest.mark.parametrize("variant", ["complete", "partial", "mixed"])
def test_the_d4rl_kitchen_datasets_where_present(variant):
    from tasks.kitchen_data import D4RL_DATASETS, find_dataset, load_kitchen_demos

    try:
        find_dataset(D4RL_DATASETS[variant])
    except DataError:
        pytest.skip(f"dataset not present: {D4RL_DATASETS[variant]} (`minari download {D4RL_DATASETS[variant]}` "
                    "on a machine with internet, then put it under <data root>/minari)")
    episodes = load_kitchen_demos(variant)
    assert all(e.obs.shape[1] == 59 and e.actions.shape[1] == 9 for e in episodes)


# -- the task ----------------------------------------------------------------------------------------

def test_the_task_refuses_what_it_does_not_take():
    from tasks.kitchen_task import KitchenTask

    task = KitchenTask()
    cfg = build("kitchen", "slfm", 0, task.defaults())
    with pytest.raises(ConfigError, match="--backend: not options of task 'kitchen'"):
        task.evaluation(cfg, {"backend": "d3il"}, None)
    with pytest.raises(ConfigError, match="Kitchen runs on FrankaKitchen-v1 only"):
        task.resolve(build("kitchen", "slfm", 0, task.defaults(), overrides={"env": {"backend": "pointmass"}}), None)
    with pytest.raises(ConfigError, match="neither one of complete, partial, mixed nor a Minari dataset id"):
        task.resolve(build("kitchen", "slfm", 0, task.defaults(), overrides={"data": {"variant": "all of it"}}), None)
    with pytest.raises(ConfigError, match="integers in"):
        task.protocol({"depths": [0.5]})
    with pytest.raises(ConfigError, match="--near: not options of task 'kitchen'"):
        task.protocol({"near": 60.0})


def test_the_after_k_rules():
    from tasks.kitchen_task import KitchenTask

    rules = KitchenTask().protocol({"depths": [0, 2]}).rules
    assert [(r.label, r.depth) for r in rules] == [("after-0", 0.0), ("after-2", 2.0)]
    steps = np.full((3, len(SUBTASKS)), NOT_DONE)
    steps[1, :1], steps[2, :2] = 40, 50  # rows with 0, 1 and 2 subtasks done
    env = SimpleNamespace(completed=(steps != NOT_DONE).sum(1))
    state = SimpleNamespace(env=env)
    assert rules[0].at(state).tolist() == [True, False, False] and rules[0].possible(state).tolist() == [False] * 3
    assert rules[1].at(state).tolist() == [False, False, True] and rules[1].possible(state).tolist() == [True, True,
                                                                                                        False]


def test_a_tiny_policy_trains_deploys_500_steps_and_branches(kitchen_root, tmp_path):
    from protocols.rollout import CallLog, Intervention, Rollouts
    from slfm_cli.core import checkpoint
    from slfm_cli.core.train import train
    from tasks.kitchen_report import handle_subtask_correlation, kitchen_summary
    from tasks.kitchen_task import KitchenTask

    task = KitchenTask()
    cfg = task.resolve(build("kitchen", "slfm", 0, task.defaults(),
                             overrides={**TINY, "data": {"variant": DATASET_ID}}), kitchen_root)
    data = task.dataset(cfg, kitchen_root)
    frames = sum(len(e.actions) for e in task.episodes(cfg, kitchen_root))
    assert data.obs.shape == (frames, 2 * 59) and data.actions.shape == (frames, 16 * 9)
    train(cfg, data, tmp_path / "run", progress=False)
    ck = checkpoint.load(tmp_path / "run", expect_task="kitchen")
    with task.evaluation(ck.cfg, {}, kitchen_root) as evaluation:
        runner = Rollouts(ck, 0, evaluation.make())
        calls = CallLog()
        final = runner.run(runner.initial(np.arange(2)), calls_log=calls)
        assert final.env.steps.tolist() == [500, 500] or final.env.completed.max() == len(SUBTASKS)
        columns = task.episode_columns(final.env, np.arange(2), evaluation)
        assert columns["order"] == final.env.orders() and columns["reset_seed"].tolist() == [0, 1]
        handles = calls.frame().sort_values(["episode", "call"]).groupby("episode").handle.apply(list)
        table = pd.DataFrame({"method": "slfm", "seed": 0, "episode": [0, 1], "handles": [handles[0], handles[1]],
                              **{k: v for k, v in columns.items()}})
        summary = kitchen_summary(table)
        assert summary.completed.iloc[0] == final.env.completed.mean()
        assert handle_subtask_correlation(table, ck.cfg.data.execute_steps, ck.policy.n_handles).shape == (8, 7)
        # branches of episode 0 at its third call: handles 0, 1 and 0 again (the exact control) for 2 calls, on a
        # 60-step horizon (the protocol's structure, at a test's cost)
        short = Rollouts(ck, 0, KitchenSimulator(max_steps=60))
        state = short.run(short.initial(np.array([0])), stop_at_call=np.array([3]))
        branches = type(state).concatenate([state.take([0])] * 3)
        forced = Intervention(first_call=np.full(3, 3), window=2, handle=np.array([0, 1, 0]),
                              noise_branch=np.zeros(3, dtype=np.int64))
        out = short.run(branches, intervention=forced)
        assert np.array_equal(out.env.physics[0], out.env.physics[2]) and out.env.orders()[0] == out.env.orders()[2]
        assert not np.array_equal(out.env.physics[0], out.env.physics[1])  # the handle moved the arm
        # stopping at the decision call and going on changes nothing: the free episode, uninterrupted
        resumed = short.run(state.take([0]))
        free = short.run(short.initial(np.array([0])))
        assert free.env.steps[0] == 60 and np.array_equal(free.env.physics, resumed.env.physics)


# -- the report's pieces on planted tables --------------------------------------------------------------

def planted_episodes() -> pd.DataFrame:
    """Two episodes with calls every 8 steps: episode 0 draws handle 0 toward the microwave (done at step 20)
    and handle 1 toward the kettle (done at 40), then handle 2 with nothing left; episode 1 draws handle 1
    toward the kettle (done at 16) and never completes anything else."""
    none = {subtask_column(t): NOT_DONE for t in SUBTASKS}
    ep0 = {**none, subtask_column("microwave"): 20, subtask_column("kettle"): 40}
    ep1 = {**none, subtask_column("kettle"): 16}
    return pd.DataFrame([{"method": "slfm", "seed": 0, "episode": 0, "handles": [0, 0, 0, 1, 1, 2], **ep0},
                         {"method": "slfm", "seed": 0, "episode": 1, "handles": [1, 1, 2], **ep1}])


def test_calls_are_attributed_to_the_subtask_they_precede():
    from tasks.kitchen_report import call_subtasks

    calls = call_subtasks(planted_episodes(), execute_steps=8)
    assert calls.step.tolist() == [0, 8, 16, 24, 32, 40, 0, 8, 16]
    assert calls.subtask.tolist() == ["microwave", "microwave", "microwave", "kettle", "kettle", "none",
                                      "kettle", "kettle", "none"]


def test_the_correlation_is_the_phi_coefficient_of_the_attributed_calls():
    from tasks.kitchen_report import handle_subtask_correlation

    corr = handle_subtask_correlation(planted_episodes(), execute_steps=8, n_handles=3)
    # attributed calls: handles 0,0,0,1,1,1,1 toward microwave x3 then kettle x4: handle 0 <-> microwave exactly
    assert corr.loc["z0", "microwave"] == pytest.approx(1.0) and corr.loc["z1", "kettle"] == pytest.approx(1.0)
    assert corr.loc["z0", "kettle"] == pytest.approx(-1.0)
    h = np.array([0, 0, 0, 1, 1, 1, 1])
    assert corr.loc["z1", "microwave"] == pytest.approx(np.corrcoef(h == 1, h == 0)[0, 1])
    assert math.isnan(corr.loc["z2", "microwave"])  # handle 2 is never drawn while a subtask is under way
    assert corr[["top burner", "hinge cabinet"]].isna().all().all()  # never completed


def test_the_heat_map_figure_is_written(tmp_path):
    from tasks.kitchen_report import handle_subtask_correlation, handle_subtask_figure

    target = handle_subtask_figure(handle_subtask_correlation(planted_episodes(), 8, 3), tmp_path / "heat.png")
    assert target.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["heat.png"]  # nothing half-written beside it


def test_the_summary_groups_reset_seeds_by_the_papers_seed_offsets():
    from tasks.kitchen_report import kitchen_summary

    completed = np.arange(24) % 5
    table = pd.DataFrame({"method": "slfm", "seed": 0, "reset_seed": np.arange(24), "completed": completed,
                          "four_target": completed.clip(0, 4), "success": completed >= 4})
    row = kitchen_summary(table).iloc[0]
    offsets = [completed[o:o + 8].mean() for o in (0, 8, 16)]
    assert row.seed_offsets == 3 and row.completed == pytest.approx(completed.mean())
    assert row.completed_sd == pytest.approx(np.std(offsets, ddof=1)) and row.success == pytest.approx(4 / 24)
