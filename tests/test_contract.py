"""Contract tests over the task registry, and the determinism contract of Avoiding rollouts."""

from __future__ import annotations

import numpy as np
import pytest
from tiny import AVOIDING as TINY_MODEL

from protocols.rollout import HANDLE, NOISE, Rollouts, RolloutState, StepLog
from slfm_cli.core import checkpoint, rng
from slfm_cli.core.config import RunConfig, build
from slfm_cli.core.methods import BUILTIN_METHODS
from slfm_cli.core.task_contract import Task
from slfm_cli.core.train import train
from tasks.avoiding import AvoidingEnv, route_string
from tasks.avoiding_pointmass import PointMassPhysics
from tasks.registry import get_task, task_names

TINY_DATA = {"crossing": {"data": {"n_samples": 64}},
             "avoiding": {"data": {"source": "scripted", "n_demos": 24}},
             "pusht": {"data": {"source": "scripted", "n_demos": 3}}}


def tiny_cfg(name: str, seed: int = 0, method: str = "slfm") -> RunConfig:
    task = get_task(name)
    return build(name, method, seed, task.defaults(), overrides=TINY_DATA[name])


def test_registry_is_complete():
    assert {"crossing", "avoiding", "pusht"} <= set(task_names())
    for name in task_names():
        task = get_task(name)
        assert task.name == name
        if type(task).configure is Task.configure:  # sizes of its own, not a run config's (the gym task's)
            assert task.obs_dim >= 1 and task.act_dim >= 1


@pytest.mark.parametrize("method", BUILTIN_METHODS)
@pytest.mark.parametrize("name", ["crossing", "avoiding", "pusht"])
def test_defaults_build_a_valid_config(name, method):
    cfg = build(name, method, 3, get_task(name).defaults())
    assert isinstance(cfg, RunConfig)
    assert (cfg.task, cfg.method, cfg.seed) == (name, method, 3)
    # the task's defaults really land in the config
    for section, values in get_task(name).defaults().items():
        for key, value in values.items():
            got = getattr(getattr(cfg, section), key)
            assert got == (tuple(map(tuple, value)) if isinstance(value, list) else value), (section, key)


@pytest.mark.parametrize("name", ["crossing", "avoiding", "pusht"])
def test_dataset_shapes_and_finiteness(name):
    task = get_task(name)
    cfg = tiny_cfg(name)
    ds = task.dataset(cfg, None)
    assert len(ds) > 0
    assert ds.obs.shape == (len(ds), task.obs_dim * cfg.data.obs_history)
    assert ds.actions.shape == (len(ds), task.act_dim * cfg.data.action_chunk)
    assert np.isfinite(ds.obs).all() and np.isfinite(ds.actions).all()
    if ds.labels is not None:
        assert ds.labels.shape == (len(ds),)
        assert ((ds.labels >= 0) & (ds.labels < cfg.model.n_handles)).all()


@pytest.mark.parametrize("name", ["crossing", "avoiding", "pusht"])
def test_dataset_is_a_function_of_the_seed(name):
    task = get_task(name)
    a, b, c = (task.dataset(tiny_cfg(name, seed), None) for seed in (4, 4, 5))
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.actions, b.actions)
    if a.labels is not None:
        np.testing.assert_array_equal(a.labels, b.labels)
    differs = a.obs.shape != c.obs.shape or not np.array_equal(a.obs, c.obs) or not np.array_equal(
        a.actions, c.actions)
    assert differs


# --- Avoiding rollouts ------------------------------------------------------------------------

N_EPISODES = 8


@pytest.fixture(scope="module")
def ck(tmp_path_factory):
    task = get_task("avoiding")
    cfg = build("avoiding", "slfm", 0, task.defaults(), overrides=TINY_MODEL)
    out = tmp_path_factory.mktemp("contract-ck")
    train(cfg, task.dataset(cfg, None), out, progress=False)
    return checkpoint.load(out)


def rollout(ck, physics, seed, episodes, steps_log=None, on_step=None) -> RolloutState:
    runner = Rollouts(ck, seed, AvoidingEnv(len(episodes), physics))
    return runner.run(runner.initial(np.asarray(episodes)), steps_log=steps_log, on_step=on_step)


def routes(state: RolloutState) -> list[str]:
    return [route_string(row) for row in state.env.route_digits]


def assert_states_equal(a: RolloutState, b: RolloutState, rows_a=None, rows_b=None):
    """Exact equality of every array of two rollout states (optionally of some rows)."""
    if rows_a is not None:
        a, b = a.take(rows_a), b.take(rows_b)
    for name in ("physics", "commanded", "steps", "done", "success", "collision", "route_digits"):
        np.testing.assert_array_equal(getattr(a.env, name), getattr(b.env, name), err_msg=name)
    for name in ("history", "chunk", "chunk_pos", "calls", "episode"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_same_seed_same_rollout(ck, physics):
    eps = np.arange(N_EPISODES)
    a, b = rollout(ck, physics, 0, eps), rollout(ck, physics, 0, eps)
    assert a.env.done.all()
    assert_states_equal(a, b)
    assert routes(a) == routes(b)
    # a fresh physics (other thread pool, other MjData) changes nothing either
    other = PointMassPhysics(nthread=1)
    try:
        assert_states_equal(a, rollout(ck, other, 0, eps))
    finally:
        other.close()


def test_other_eval_seed_other_rollout(ck, physics):
    eps = np.arange(N_EPISODES)
    a, b = rollout(ck, physics, 0, eps), rollout(ck, physics, 1, eps)
    assert not np.array_equal(a.env.physics, b.env.physics)


class _Pause(Exception):
    pass


def test_snapshot_restore_continues_bit_identically(ck, physics):
    eps = np.arange(N_EPISODES)
    full = rollout(ck, physics, 0, eps)
    assert full.env.steps.min() > 10  # every episode is still running at the snapshot

    runner = Rollouts(ck, 0, AvoidingEnv(N_EPISODES, physics))
    state = runner.initial(eps)
    count = {"steps": 0}

    def pause_after_ten(_live):
        count["steps"] += 1
        if count["steps"] == 10:
            raise _Pause

    with pytest.raises(_Pause):
        runner.run(state, on_step=pause_after_ten)
    state.env = runner.env.snapshot()
    assert (state.env.steps == 10).all() and (state.chunk_pos == 2).all()  # mid-chunk
    snap = RolloutState(env=state.env.copy(), history=state.history.copy(), chunk=state.chunk.copy(),
                        chunk_pos=state.chunk_pos.copy(), calls=state.calls.copy(),
                        episode=state.episode.copy())
    first = runner.run(state)
    assert_states_equal(first, full)
    again = runner.run(snap)
    assert_states_equal(again, full)


def test_env_step_independent_of_batch(physics):
    """The physics half of the batch-composition contract: a row steps the same alone or in a batch."""
    g = np.random.default_rng(0)
    actions = g.normal(0.0, 0.004, (40, N_EPISODES, 2)) + np.array([0.0, 0.006])
    batch = AvoidingEnv(N_EPISODES, physics)
    alone = [AvoidingEnv(1, physics) for _ in range(N_EPISODES)]
    for t in range(40):
        batch.step(actions[t])
        for i, env in enumerate(alone):
            env.step(actions[t, i:i + 1])
    for i, env in enumerate(alone):
        np.testing.assert_array_equal(env.snapshot().physics[0], batch.snapshot().physics[i])
        assert env.routes()[0] == batch.routes()[i]


def test_draws_independent_of_batch():
    eps = np.arange(N_EPISODES)
    for purpose, fn in ((NOISE, rng.normal), (HANDLE, rng.uniform)):
        batch = fn(0, eps, 3, purpose, 8)
        for e in eps:
            np.testing.assert_array_equal(fn(0, [e], 3, purpose, 8)[0], batch[e])


def test_episode_alone_equals_episode_in_batch(ck, physics):
    eps = np.arange(N_EPISODES)
    log = StepLog()
    batch = rollout(ck, physics, 0, eps, steps_log=log)
    for e in eps:
        alone = rollout(ck, physics, 0, [e])
        assert_states_equal(alone, batch, [0], [e])
