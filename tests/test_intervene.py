"""The same-prefix counterfactual protocol on Avoiding (protocols/intervene.py)."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest
from cli_errors import single_error
from tiny import avoiding_intervene, train_avoiding
from typer.testing import CliRunner

import protocols.intervene as iv_mod
import protocols.rollout as rollout_mod
from protocols.intervene import parse_pairs, replay_prefix
from protocols.rollout import Intervention, Rollouts, RolloutState, StepLog
from slfm_cli.cli import app
from slfm_cli.core import checkpoint
from slfm_cli.core.config import ConfigError
from tasks.avoiding import AvoidingEnv
from tasks.avoiding_pointmass import PointMassPhysics
from tasks.avoiding_task import parse_depths

COLUMNS = ["method", "seed", "state_id", "decision_step", "intervention", "handle_a", "handle_b", "route_a",
           "route_b", "success_a", "success_b", "future_sep_m"]
runner = CliRunner()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return train_avoiding(tmp_path_factory.mktemp("intervene"))


@pytest.fixture(scope="module")
def cks(runs):
    return {m: checkpoint.load(p) for m, p in runs.items()}


# --- parse_pairs and the CLI's argument errors ---------------------------------------------------

def test_parse_pairs_all_and_lists():
    assert parse_pairs("all", 4) == ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    assert parse_pairs(" all ", 2) == ((0, 1),)
    assert parse_pairs("0-1,2-3", 4) == ((0, 1), (2, 3))
    assert parse_pairs("3-1, 0 - 2", 4) == ((1, 3), (0, 2))
    assert parse_pairs("0-1,1-0", 4) == ((0, 1),)


@pytest.mark.parametrize("text", ["0-4", "5-1", "0-0", "a-b", "0-", "", "1,2", "0-1,", "-1-2", "0-1-2"])
def test_parse_pairs_rejects(text):
    with pytest.raises(ConfigError) as err:
        parse_pairs(text, 4)
    message = str(err.value)
    assert message and "\n" not in message and message.startswith("--pairs")


@pytest.mark.parametrize("args,needle", [
    (["--pairs", "0-9"], "handle 9"),
    (["--pairs", "junk"], "junk"),
    (["--window", "0"], "--window"),
    (["--states", "0"], "--states"),
    (["--entropy-threshold", "1.5"], "--entropy-threshold"),
])
def test_cli_argument_errors(runs, tmp_path, args, needle):
    result = runner.invoke(app, ["intervene", "--checkpoint", str(runs["slfm"]), "--out", str(tmp_path),
                                 "--no-progress", *args])
    assert needle in single_error(result)
    assert not list(tmp_path.iterdir())


# --- replay -------------------------------------------------------------------------------------

N_FREE = 8


def free_rollout(ck, physics):
    """Free rollout of N_FREE episodes with the full rollout state recorded after every control step."""
    runner = Rollouts(ck, 0, AvoidingEnv(N_FREE, physics))
    state = runner.initial(np.arange(N_FREE))
    after: list[RolloutState] = []

    def record(_live):
        after.append(RolloutState(env=runner.env.snapshot(), history=state.history.copy(),
                                  chunk=state.chunk.copy(), chunk_pos=state.chunk_pos.copy(),
                                  calls=state.calls.copy(), episode=state.episode.copy()))

    log = StepLog()
    final = runner.run(state, steps_log=log, on_step=record)
    return final, after, log


def assert_rows_equal(a: RolloutState, rows_a, b: RolloutState, rows_b):
    a, b = a.take(np.asarray(rows_a)), b.take(np.asarray(rows_b))
    for name in ("physics", "commanded", "steps", "done", "success", "collision", "route_digits"):
        np.testing.assert_array_equal(getattr(a.env, name), getattr(b.env, name), err_msg=name)
    for name in ("history", "chunk", "chunk_pos", "calls", "episode"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def trajectories(log: StepLog, min_step: int = 0) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for _, ep, step, obs in log.rows:
        for e, s, o in zip(ep, step, obs, strict=True):
            if s > min_step:
                out[(int(e), int(s))] = o
    return out


def test_replayed_decision_state_equals_original(cks, physics):
    """All episodes replayed to the same decision call: same batch, so exact equality is owed."""
    ck = cks["slfm"]
    final, after, log = free_rollout(ck, physics)
    execute = ck.cfg.data.execute_steps
    call = min(3, int(final.calls.min()) - 1)  # every episode is alive when it is made
    assert call >= 2
    runner = Rollouts(ck, 0, AvoidingEnv(N_FREE, physics))
    prefix = replay_prefix(runner, np.arange(N_FREE), np.full(N_FREE, call))
    original = after[call * execute - 1]
    assert (prefix.calls == call).all() and (prefix.env.steps == call * execute).all()
    assert_rows_equal(prefix, np.arange(N_FREE), original, np.arange(N_FREE))
    # continuing freely reproduces the original remainder exactly
    rest = StepLog()
    cont = runner.run(prefix, steps_log=rest)
    assert_rows_equal(cont, np.arange(N_FREE), final, np.arange(N_FREE))
    got, want = trajectories(rest), trajectories(log, min_step=call * execute)
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key])


def test_replayed_subset_with_mixed_decision_calls_equals_original(cks, physics):
    ck = cks["slfm"]
    final, after, _ = free_rollout(ck, physics)
    execute = ck.cfg.data.execute_steps
    episodes = np.flatnonzero(final.calls >= 4)[:3]
    calls = np.array([2, 3, 2])[: len(episodes)]
    assert len(episodes) >= 2
    runner = Rollouts(ck, 0, AvoidingEnv(len(episodes), physics))
    prefix = replay_prefix(runner, episodes, calls)
    for i, (e, c) in enumerate(zip(episodes, calls, strict=True)):
        assert_rows_equal(prefix, [i], after[c * execute - 1], [e])


# --- matched streams ----------------------------------------------------------------------------

class SpyRollouts(Rollouts):
    """Records, per policy call and row, the draws and forced handle the policy receives."""

    def __init__(self, *args):
        super().__init__(*args)
        self.seen: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, int]] = {}
        real = rollout_mod.sample_rows

        def spy(policy, obs, handle_u, eps, handle=None):
            forced = handle.numpy() if handle is not None else np.full(len(obs), -1)
            for row, call, u, e, h in zip(self._rows, self._calls, handle_u.numpy(), eps.numpy(), forced,
                                          strict=True):
                self.seen[(int(row), int(call))] = (u.copy(), e.copy(), int(h))
            return real(policy, obs, handle_u, eps, handle=handle)

        self._spy = spy

    def policy_call(self, state, rows, intervention, calls_log, schedule=None):
        self._rows, self._calls = rows.copy(), state.calls[rows].copy()
        real = rollout_mod.sample_rows
        rollout_mod.sample_rows = self._spy  # policy_call looks it up in its module at call time
        try:
            super().policy_call(state, rows, intervention, calls_log, schedule)
        finally:
            rollout_mod.sample_rows = real


@pytest.mark.parametrize("method", ["slfm", "fm"])
def test_branches_draw_identically_outside_the_window(cks, physics, method):
    ck = cks[method]
    decision, window = 1, 2
    episode = np.array([5])
    base = Rollouts(ck, 0, AvoidingEnv(1, physics))
    prefix = replay_prefix(base, episode, np.array([decision]))
    branches = prefix.take([0, 0])
    if method == "slfm":
        iv = Intervention(first_call=np.full(2, decision), window=window, handle=np.array([0, 1]),
                          noise_branch=np.zeros(2, dtype=np.int64))
    else:
        iv = Intervention(first_call=np.full(2, decision), window=window, handle=np.full(2, -1),
                          noise_branch=np.array([1, 2]))
    spy = SpyRollouts(ck, 0, AvoidingEnv(2, physics))
    final = spy.run(branches, intervention=iv)
    common = sorted({c for (r, c) in spy.seen if r == 0} & {c for (r, c) in spy.seen if r == 1})
    assert common[0] == decision and any(c >= decision + window for c in common)
    for c in common:
        (u0, e0, h0), (u1, e1, h1) = spy.seen[(0, c)], spy.seen[(1, c)]
        np.testing.assert_array_equal(u0, u1)  # the handle uniform is never branched
        inside = decision <= c < decision + window
        if inside and method == "slfm":
            assert (h0, h1) == (0, 1)
            np.testing.assert_array_equal(e0, e1)
        elif inside:
            assert (h0, h1) == (-1, -1) and not np.array_equal(e0, e1)
        else:
            assert (h0, h1) == (-1, -1)
            np.testing.assert_array_equal(e0, e1)
    assert final.calls.min() > decision + window


@pytest.mark.parametrize("method", ["slfm", "fm"])
def test_same_intervention_twice_gives_identical_branches(cks, physics, method):
    ck = cks[method]
    prefix = replay_prefix(Rollouts(ck, 0, AvoidingEnv(1, physics)), np.array([2]), np.array([1]))
    handle = np.array([2, 2]) if method == "slfm" else np.full(2, -1)
    branch = np.zeros(2, dtype=np.int64) if method == "slfm" else np.array([3, 3])
    iv = Intervention(first_call=np.ones(2, dtype=np.int64), window=3, handle=handle, noise_branch=branch)
    log = StepLog()
    final = Rollouts(ck, 0, AvoidingEnv(2, physics)).run(prefix.take([0, 0]), intervention=iv, steps_log=log)
    assert_rows_equal(final, [0], final, [1])
    for rows, _, _, obs in log.rows:
        assert list(rows) == [0, 1]
        np.testing.assert_array_equal(obs[0], obs[1])


# --- the protocol end to end --------------------------------------------------------------------

def cfg_for(**kw) -> dict:
    base = {"pairs": parse_pairs("all", 4), "window": 2, "n_states": 6, "candidates": 8, "chunk": 2, "seed": 0}
    return {**base, **kw}


@pytest.fixture(scope="module")
def tables(cks, tmp_path_factory):
    out = {}
    for method, ck in cks.items():
        path, timing = avoiding_intervene(ck, PointMassPhysics(), tmp_path_factory.mktemp(f"iv-{method}"), "t",
                                          **cfg_for())
        assert not (path.parent / ".intervene-t").exists()  # parts removed once the table is written
        out[method] = pd.read_parquet(path)
    return out


@pytest.mark.parametrize("method", ["slfm", "fm"])
def test_final_table_shape(tables, method):
    table = tables[method]
    assert set(COLUMNS) <= set(table.columns)
    changed, control = ("change_handle", "same_handle") if method == "slfm" else ("noise_resample", "same_noise")
    kinds = {changed, control} | ({iv_mod.NOISE_CONTROL} if method == "slfm" else set())
    assert set(table.intervention) == kinds
    assert table.state_id.nunique() == 6 and (table.method == method).all() and (table.seed == 0).all()
    assert (table.decision_rule == "band").all() and table.decision_depth.isna().all()
    for _, g in table.groupby("state_id"):
        ch, co = g[g.intervention == changed], g[g.intervention == control]
        assert len(ch) == 6 and len(co) == 4
        assert g.decision_state.nunique() == 1 and g.route_at_decision.nunique() == 1
        if method == "slfm":  # the same handle held with its own noise inside the window
            noise = g[g.intervention == iv_mod.NOISE_CONTROL]
            assert sorted(noise.handle_a) == [0, 1, 2, 3] and (noise.handle_a == noise.handle_b).all()
        assert sorted(zip(ch.handle_a, ch.handle_b, strict=True)) == list(itertools.combinations(range(4), 2))
        assert sorted(co.handle_a) == [0, 1, 2, 3] and (co.handle_a == co.handle_b).all()
        assert g.decision_step.nunique() == 1
    assert (table.future_sep_m >= 0).all() and np.isfinite(table.future_sep_m).all()


@pytest.mark.parametrize("method", ["slfm", "fm"])
def test_same_handle_controls_replay_exactly(tables, method):
    table = tables[method]
    control = table[table.intervention.isin(["same_handle", "same_noise"])]
    assert len(control) == 6 * 4
    assert (control.future_sep_m == 0.0).all()
    assert (control.route_a == control.route_b).all()
    assert (control.success_a == control.success_b).all()
    assert (control.steps_a == control.steps_b).all()
    # and the intervention does change something somewhere
    assert (table[~table.index.isin(control.index)].future_sep_m > 0).any()


def test_resume_after_interruption(cks, tables, tmp_path, monkeypatch):
    ck = cks["slfm"]
    real = iv_mod.run_chunk
    calls = {"n": 0}

    def interrupted(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(iv_mod, "run_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        avoiding_intervene(ck, PointMassPhysics(), tmp_path, "t", **cfg_for())
    parts = tmp_path / ".intervene-t"
    assert sorted(p.name for p in parts.glob("part-*.parquet")) == ["part-0000.parquet"]
    assert (parts / "states.parquet").exists()

    # other arguments into the same parts folder are refused, and leave the parts alone
    with pytest.raises(ConfigError) as err:
        avoiding_intervene(ck, PointMassPhysics(), tmp_path, "t", **cfg_for(window=3))
    assert "other arguments" in str(err.value) and "\n" not in str(err.value)
    assert sorted(p.name for p in parts.glob("part-*.parquet")) == ["part-0000.parquet"]

    chunks = []

    def counting(ck_, task_, cfg_, states, *args, **kw):
        chunks.append(states.state_id.tolist())
        return real(ck_, task_, cfg_, states, *args, **kw)

    monkeypatch.setattr(iv_mod, "run_chunk", counting)
    path, _ = avoiding_intervene(ck, PointMassPhysics(), tmp_path, "t", **cfg_for())
    assert chunks == [[2, 3], [4, 5]]  # only the missing parts are computed
    resumed = pd.read_parquet(path)
    pd.testing.assert_frame_equal(resumed, tables["slfm"])
    assert not resumed.duplicated(["state_id", "intervention", "handle_a", "handle_b"]).any()
    assert not parts.exists()


# --- decision rules ------------------------------------------------------------------------------

@pytest.mark.parametrize("text,decision,needle", [
    ("", "depth", "needs --depths"), ("0.1,-0.1", "depth", "strictly increasing"), ("0.1,0.1", "depth", "strictly"),
    ("-0.2,0.4", "depth", "finish line"), ("a", "depth", "numbers"), ("-0.2", "band", "needs --decision depth"),
    ("", "deep", "--decision must be one of")])
def test_parse_depths_rejects(text, decision, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_depths(text, decision)


def test_depth_rule_finds_prefixes_past_each_depth(cks, physics, tmp_path):
    """Every depth past the start gives decision calls after a real prefix, from the same free episodes."""
    depths = (-0.25, -0.2)
    # the depth rule: no entropy test
    path, _ = avoiding_intervene(cks["slfm"], physics, tmp_path, "d", decision="depth", depths=depths,
                                 **cfg_for(n_states=4, candidates=6))
    table = pd.read_parquet(path)
    assert set(table.decision_rule) == {"depth>=-0.25", "depth>=-0.2"}
    # every row records its rule's definition: the depth rule's default threshold 0, no minimum prefix
    assert (table.entropy_threshold == 0.0).all() and (table.min_prefix_calls == 0).all()
    for _, g in table.groupby("decision_depth"):
        assert (g.decision_step > 0).all() and g.state_id.nunique() == 4
    # a deeper rule never decides earlier in the same episode
    first = table.drop_duplicates(["decision_rule", "episode"]).pivot(index="episode", columns="decision_depth",
                                                                         values="decision_call").dropna()
    assert (first[-0.2] >= first[-0.25]).all()
    control = table[table.intervention == "same_handle"]
    assert (control.future_sep_m == 0.0).all() and (control.route_a == control.route_b).all()
    # the exact controls of each rule's first PATH_STATES states carry the branch's path from the decision on
    with_path = control[control.path.notna()]
    assert len(with_path) == 2 * min(4, iv_mod.PATH_STATES) * 4
    for row in with_path.itertuples():
        assert len(row.path) == 2 * (row.steps_a - row.decision_step)
    assert table[table.intervention != "same_handle"].path.isna().all()
    # the chunk gap is 0 exactly when the two branches' first chunks coincide
    assert (control.first_chunk_gap == 0).all()
    assert (table[table.intervention == "change_handle"].first_chunk_gap > 0).all()
    from slfm_cli.report.protocol import intervention_section

    text = intervention_section(table.assign(backend="pointmass", l3_radius=0.025, preset="custom",
                                             execute_steps=4), tmp_path)
    assert (tmp_path / "intervention_branches.png").exists() and "Chunk gap (mm)" in text


def test_min_prefix_calls_delays_the_band_decision(cks, physics, tmp_path):
    path, _ = avoiding_intervene(cks["fm"], physics, tmp_path, "m",
                                 **cfg_for(min_prefix_calls=3, entropy_threshold=0.0, n_states=3, candidates=4))
    table = pd.read_parquet(path)
    assert (table.decision_call >= 3).all()


def test_cli_depth_errors_before_any_work(runs, tmp_path):
    result = runner.invoke(app, ["intervene", "--checkpoint", str(runs["slfm"]), "--out", str(tmp_path / "o"),
                                 "--decision", "depth", "--depths", "0.2,-0.1"])
    single_error(result, "strictly increasing")
    assert not (tmp_path / "o").exists()
