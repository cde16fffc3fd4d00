"""The task contract, checked on every registered task (plugins included): a tiny run of its smallest
configuration is trained and taken through deployment, the same-prefix protocol and restore, and must keep
the contract's promises (slfm_cli/core/task_contract.py): reruns are bit-identical, an episode alone equals
itself inside a batch, a replayed prefix is the free rollout's own, the exact controls change nothing, and a
state's labels survive snapshot, take and restore."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from protocols.deploy import deploy, episodes_schema, steps_schema
from protocols.intervene import InterveneConfig, find_matched_states, intervene, parse_pairs, replay_prefix
from protocols.rollout import Rollouts, StepLog, per_row
from slfm_cli.core import checkpoint
from slfm_cli.core.config import build
from slfm_cli.core.train import train
from tasks.registry import get_task, task_names

# The generic gymnasium task is bound to an env by a run's [gym] section: its plugin subclasses (the example's
# forks) are what exercises it here.
SIMULATED = [name for name in task_names() if get_task(name).simulated and name != "gym"]
EPISODES = 6


@pytest.fixture(scope="module", params=SIMULATED)
def run(request, tmp_path_factory):
    """(task, its evaluation on the smallest run's setting, checkpoints of slfm and fm)."""
    task = get_task(request.param)
    root = tmp_path_factory.mktemp(f"contract-{task.name}")
    cks = {}
    for method in ("slfm", "fm"):
        cfg = task.resolve(build(task.name, method, 0, task.defaults(), overrides=task.smallest_run(root / "data")),
                           root / "data")
        train(cfg, task.dataset(cfg, root / "data"), root / method, progress=False)
        cks[method] = checkpoint.load(root / method)
    with task.evaluation(cks["slfm"].cfg, task.smallest_evaluation(), root / "data") as evaluation:
        yield task, evaluation, cks


def _plain(df: pd.DataFrame) -> pd.DataFrame:
    return df.assign(handles=df.handles.map(list))


def test_a_rerun_is_bit_identical_and_an_episode_alone_is_itself_in_a_batch(run):
    task, evaluation, cks = run
    for ck in cks.values():
        a, steps_a, _ = deploy(ck, task, evaluation, 0, EPISODES, progress=False)
        b, steps_b, _ = deploy(ck, task, evaluation, 0, EPISODES, progress=False)
        alone, steps_alone, _ = deploy(ck, task, evaluation, 0, EPISODES, progress=False, batch=False)
        pd.testing.assert_frame_equal(_plain(a), _plain(b))
        pd.testing.assert_frame_equal(steps_a, steps_b)
        pd.testing.assert_frame_equal(_plain(a), _plain(alone))
        pd.testing.assert_frame_equal(steps_a, steps_alone)
        # the tables hold what their schemas declare
        for df, schema in ((a, episodes_schema(task)), (steps_a, steps_schema(task))):
            assert set(schema.columns) <= set(df.columns)
        labels = task.outcome_labels
        if labels is not None:  # a successful episode's label is one of the set (a failed one may be partial)
            assert set(a[a.success][task.outcome_name]) <= set(labels)


def test_a_replayed_prefix_is_the_free_rollouts_own(run):
    task, evaluation, cks = run
    ck = cks["slfm"]
    sim = evaluation.make()
    try:
        runner = Rollouts(ck, 0, sim)
        log = StepLog()
        free = runner.run(runner.initial(np.arange(EPISODES)), steps_log=log)
        frames = per_row(log, EPISODES)
        calls = np.maximum(free.calls // 2, 1)
        prefix = replay_prefix(runner, np.arange(EPISODES), calls)
        for e in range(EPISODES):
            n = int(task.episode_steps(prefix.env)[e])
            if n:
                np.testing.assert_array_equal(prefix.history[e, -1], frames[e][n - 1])
    finally:
        sim.close()


def test_the_exact_controls_change_nothing(run, tmp_path):
    task, evaluation, cks = run
    protocol = task.protocol({})
    prefix = task.pair_outcome_prefix or task.outcome_name
    for method, ck in cks.items():
        # every pair of up to four handles; of more (Kitchen's eight: 28 pairs), two disjoint ones, as cheap
        pairs = parse_pairs("all" if ck.cfg.model.n_handles <= 4 else "0-1,2-3", ck.cfg.model.n_handles)
        cfg = InterveneConfig(pairs=pairs, window=2, n_states=2, candidates=16,
                              chunk=2, seed=0, entropy_threshold=0.0, task_options=protocol.options)
        states = find_matched_states(ck, cfg, protocol, evaluation)
        assert len(states), f"the tiny {method} run of task '{task.name}' meets no decision rule in 16 episodes"
        path, _ = intervene(ck, task, cfg, protocol, evaluation, tmp_path / method, "contract", progress=False)
        table = pd.read_parquet(path)
        exact = table[table.intervention.isin(["same_handle", "same_noise"])]
        assert len(exact) and (exact[f"{prefix}_a"] == exact[f"{prefix}_b"]).all()
        assert (exact.success_a == exact.success_b).all() and (exact.steps_a == exact.steps_b).all()
        again = pd.read_parquet(intervene(ck, task, cfg, protocol, evaluation, tmp_path / f"{method}-again",
                                          "contract", progress=False)[0])
        pd.testing.assert_frame_equal(table, again)


def test_labels_survive_snapshot_take_and_restore(run):
    task, evaluation, cks = run
    sim, other = evaluation.make(), evaluation.make()
    try:
        runner = Rollouts(cks["fm"], 0, sim)
        final = runner.run(runner.initial(np.arange(EPISODES)))
        labels, success = task.outcomes(final.env), task.success(final.env)
        other.restore(final.env)
        assert task.outcomes(other.snapshot()) == labels
        order = np.array([3, 1, 1, 0])
        taken = final.env.take(order)
        assert task.outcomes(taken) == [labels[i] for i in order]
        np.testing.assert_array_equal(task.success(taken), success[order])
        joined = type(final.env).concatenate([final.env.take([0]), final.env.take([2, 4])])
        assert task.outcomes(joined) == [labels[i] for i in (0, 2, 4)]
    finally:
        sim.close()
        other.close()
