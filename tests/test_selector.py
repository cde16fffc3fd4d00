"""The handle-selection problem as a gymnasium environment (protocols/selector.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from protocols.control import TaskEvaluation, rollout_schedules
from protocols.selector import SelectorBatch, SelectorEnv
from slfm_cli.core import checkpoint
from slfm_cli.core.config import ConfigError, build
from slfm_cli.core.tables import META_DIGEST, ROWS_DIGEST
from slfm_cli.core.train import train
from tasks.avoiding_task import AvoidingTask
from tasks.registry import get_task

TINY = {"model": {"width": 16, "depth": 1, "head_depth": 0, "n_steps": 2},
        "train": {"epochs": 2, "batch_size": 256, "checkpoint_every": 1},
        "data": {"source": "scripted", "n_demos": 24}}


@pytest.fixture(scope="module")
def cks(tmp_path_factory):
    root = tmp_path_factory.mktemp("selector")
    task = get_task("avoiding")
    out = {}
    for method in ("slfm", "fm"):
        cfg = task.resolve(build("avoiding", method, 0, task.defaults(), overrides=TINY), None)
        train(cfg, task.dataset(cfg, None), root / method, progress=False)
        out[method] = checkpoint.load(root / method)
    return out


@pytest.fixture(scope="module")
def bench(physics):
    """The point-mass Avoiding evaluation the selector's episodes run on."""
    task = AvoidingTask()
    return TaskEvaluation(task, task.on_physics(physics))


def play(env, episode, actions, target=None):
    obs, info = env.reset(options={"episode": episode, **({"target": target} if target else {})})
    trace, reward, done, i = [obs], 0.0, False, 0
    while not done:
        obs, reward, done, _, step_info = env.step(actions[min(i, len(actions) - 1)])
        trace.append(obs)
        i += 1
    return np.stack(trace), reward, {**info, **step_info}, i


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
def test_passes_gymnasiums_env_checker(cks, physics, bench):
    from gymnasium.utils.env_checker import check_env

    check_env(SelectorEnv(cks["slfm"], bench), skip_render_check=True)


def test_a_played_schedule_is_the_open_loop_schedule(cks, physics, bench):
    """Choosing handles slot by slot gives exactly the rollout `slfm control` scores for that schedule."""
    env = SelectorEnv(cks["slfm"], bench, every=2, slots=3)
    for episode, schedule in ((3, [0, 2, 1]), (8, [3, 3, 0]), (11, [1, 0, 2])):
        _, reward, info, decisions = play(env, episode, schedule, target="012")
        ref = rollout_schedules(cks["slfm"], bench, 0, np.array([schedule]), np.array([episode]), every=2)
        assert info["route"] == ref.route[0] and info["success"] == bool(ref.success[0])
        assert reward == float(ref.route[0] == "012" and ref.success[0])
        assert 1 <= decisions <= 3


def test_with_zero_source_noise_a_played_schedule_is_the_deterministic_open_loop_one(cks, physics, bench):
    """The selector forces the handle's mean as `slfm control --source-noise zero` does, and fixes the draws of
    the calls after its last slot: the same rollout as the open-loop schedule, the same on every stream."""
    schedule = [0, 1, 2]  # 3 slots x 5 calls, shorter than the episodes
    env = SelectorEnv(cks["slfm"], bench, slots=len(schedule), zero_noise=True)
    traces = []
    for episode in (0, 7):
        trace, reward, info, _ = play(env, episode, schedule, target="012")
        ref = rollout_schedules(cks["slfm"], bench, 0, np.array([schedule]), np.array([episode]), every=5,
                                zero_noise=True, fixed_tail=True)
        assert info["route"] == ref.route[0] and info["success"] == bool(ref.success[0])
        traces.append(trace)
    np.testing.assert_array_equal(traces[0], traces[1])
    drawn = SelectorEnv(cks["slfm"], bench, slots=len(schedule))
    assert not np.array_equal(play(drawn, 0, schedule)[0], play(drawn, 7, schedule)[0])


def test_same_episode_and_actions_give_the_same_trace(cks, physics, bench):
    env = SelectorEnv(cks["slfm"], bench)
    a = play(env, 5, [1, 2, 3, 0])
    b = play(env, 5, [1, 2, 3, 0])
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1:3] == b[1:3]
    c = play(env, 5, [0, 0, 0, 0])
    assert c[0].shape[1] == a[0].shape[1] and not np.array_equal(a[0][-1], c[0][-1])


def test_observation_holds_the_policy_state_target_and_slot(cks, physics, bench):
    env = SelectorEnv(cks["slfm"], bench, targets=("012", "101"))
    obs, info = env.reset(options={"episode": 0, "target": "101"})
    batch = env.batch
    route = obs[batch.obs_size:batch.obs_size + 24]
    assert route.sum() == 1 and np.flatnonzero(route)[0] == 12 + 0 * 4 + 1  # route index of "101"
    assert obs[batch.obs_size + 24:].tolist() == [1, 0, 0, 0] and info["target"] == "101"
    # drawn targets come from their own stream: the same episode always draws the same target
    assert env.reset(options={"episode": 7})[1]["target"] == env.reset(options={"episode": 7})[1]["target"]


def test_refuses_methods_without_handles_and_bad_actions(cks, physics, bench):
    with pytest.raises(ConfigError, match="no handles"):
        SelectorBatch(cks["fm"], bench, 0)
    env = SelectorEnv(cks["slfm"], bench)
    env.reset(options={"episode": 0})
    with pytest.raises(ValueError, match="action must lie in Discrete"):
        env.step(4)


def test_ppo_selector_through_the_command_is_reproducible(tmp_path, monkeypatch):
    pytest.importorskip("stable_baselines3", reason="the PPO selector needs the optional extra slfm[rl]")
    import tempfile

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    from typer.testing import CliRunner

    from slfm_cli.cli import app
    from slfm_cli.core.tables import read_table

    runner = CliRunner()
    run = tmp_path / "run"
    sets = [f"--set={k}" for k in ("data.source=scripted", "env.backend=pointmass", "model.width=16",
                                   "model.depth=1", "model.head_depth=0", "data.n_demos=24")]
    assert runner.invoke(app, ["train", "--task", "avoiding", *sets, "--epochs", "2", "--out", str(run),
                               "--no-progress"]).exit_code == 0
    args = ["control", "--checkpoint", str(run), "--search", "ppo", "--ppo-steps", "64", "--ppo-envs", "8",
            "--targets", "000,012", "--fit-episodes", "0-1", "--test-episodes", "1000-1031", "--every", "3"]
    tables = []
    for out in ("a", "b"):
        result = runner.invoke(app, [*args, "--out", str(tmp_path / out)])
        assert result.exit_code == 0, result.output
        table, meta = read_table(tmp_path / out / "avoiding_control-slfm-s0-ppo-every3-fit0-1.parquet")
        tables.append(table)
        assert meta["ppo"]["timesteps"] == 64 and meta["timing"]["bc_accuracy"] >= 0
        assert 1 <= meta["timing"]["bc_epochs"] <= meta["ppo"]["bc_epochs"]
    assert tables[0].equals(tables[1])
    assert list(scratch.glob("SB3-*")) == [], "PPO left SB3 logger folders in the temp dir"
    t = tables[0]
    assert t.target.tolist() == ["000", "012"] and (t.schedule == "closed loop").all()
    assert {"open_loop_schedule", "open_loop_test_success"} <= set(t.columns)
    assert t.search.str.startswith("ppo").all() and t.test_success.between(0, 1).all()
    # the PPO selector over the deterministic source: its scheduled calls take the handle's mean, so with the
    # slots past the episode's end every held-out stream gives one rollout (success 0 or 1 per target)
    zero = runner.invoke(app, [*args, "--every", "5", "--slots", "50", "--source-noise", "zero", "--warm-start",
                               "cem", "--population", "4", "--elites", "2", "--iterations", "1",
                               "--out", str(tmp_path / "z")])
    assert zero.exit_code == 0, zero.output
    z, meta = read_table(tmp_path / "z" / "avoiding_control-slfm-s0-ppo-slots50-noise-zero-fit0-1.parquet")
    assert meta["control"]["source_noise"] == "zero" and (z.source_noise == "zero").all()
    assert set(z.test_success) <= {0.0, 1.0} and set(z.open_loop_test_success) <= {0.0, 1.0}
    # the warm start reproduces every elite decision on this deterministic problem, so before PPO the cloned
    # actor scores exactly what the elites score
    assert meta["timing"]["bc_accuracy"] == 1.0
    assert (z.warm_start_test_success == z.open_loop_test_success).all()
    # in-sample is the selector's own score on the fit streams; a table made before that column holds the
    # elites' there, and the report reads it as not measured
    import pyarrow.parquet as pq

    from slfm_cli.report.loading import collect

    assert (collect([tmp_path / "z"])["avoiding_control"].fit_success == z.fit_success).all()
    legacy = tmp_path / "legacy" / "avoiding_control-slfm-s0-ppo-slots50-noise-zero-fit0-1.parquet"
    legacy.parent.mkdir()
    older = pq.read_table(tmp_path / "z" / legacy.name).drop(["open_loop_fit_success"])
    meta = json.loads(older.schema.metadata[b"slfm"])  # tables of then recorded no digests
    meta = {k: v for k, v in meta.items() if k not in (ROWS_DIGEST, META_DIGEST)}
    pq.write_table(older.replace_schema_metadata({b"slfm": json.dumps(meta).encode()}), legacy)
    assert collect([legacy.parent])["avoiding_control"].fit_success.isna().all()
    bad = runner.invoke(app, [*args, "--warm-start", "random", "--out", str(tmp_path / "c")])
    assert bad.exit_code == 1 and "--warm-start must be one of" in bad.output


def _noise_steering(ck, space: str):
    from protocols.control import ControlConfig, steering_for

    atoms = 4 if space == "codebook" else 0
    cfg = ControlConfig(targets=("012",), interface="noise", noise_space=space, atoms=atoms,
                        search="exhaustive" if space == "codebook" else "cem")
    return steering_for(ck, cfg)


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
# the noise Box is the source's own scale (a fresh PPO actor, mean 0 and s.d. 1, samples the source), not [-1, 1]
@pytest.mark.filterwarnings("ignore:.*we recommend using a symmetric and normalized space")
@pytest.mark.parametrize("space", ["codebook", "continuous"])
def test_the_noise_selector_passes_gymnasiums_env_checker(cks, bench, space):
    from gymnasium.utils.env_checker import check_env

    for method in ("fm", "slfm"):
        env = SelectorEnv(cks[method], bench, steering=_noise_steering(cks[method], space))
        check_env(env, skip_render_check=True)
        if space == "continuous":
            assert env.action_space.shape == (cks[method].policy.initial_noise_dim,)
            assert env.action_space.high.max() == 3.0


def test_a_played_noise_schedule_is_the_open_loop_noise_schedule(cks, physics, bench):
    from protocols.control import Plans

    for space in ("codebook", "continuous"):
        steering = _noise_steering(cks["fm"], space)
        env = SelectorEnv(cks["fm"], bench, every=2, slots=3, steering=steering)
        d = steering.noise_dim
        actions = [1, 3, 0] if space == "codebook" else [np.full(d, 0.5, np.float32), np.zeros(d, np.float32),
                                                          np.full(d, -1.0, np.float32)]
        _, reward, info, _ = play(env, 5, actions, target="012")
        noise = steering.atoms[np.array(actions)] if space == "codebook" else np.stack(actions).astype(np.float64)
        ref = rollout_schedules(cks["fm"], bench, 0, Plans(np.full((1, 3), -1), noise[None]), np.array([5]), 2)
        assert info["route"] == ref.route[0] and info["success"] == bool(ref.success[0])


def test_ppo_noise_selector_through_the_command(tmp_path):
    pytest.importorskip("stable_baselines3", reason="the PPO selector needs the optional extra slfm[rl]")
    from typer.testing import CliRunner

    from slfm_cli.cli import app
    from slfm_cli.core.tables import read_table

    runner = CliRunner()
    run = tmp_path / "run"
    sets = [f"--set={k}" for k in ("data.source=scripted", "env.backend=pointmass", "model.width=16",
                                   "model.depth=1", "model.head_depth=0", "data.n_demos=24")]
    assert runner.invoke(app, ["train", "--task", "avoiding", "--method", "fm", *sets, "--epochs", "2", "--out",
                               str(run), "--no-progress"]).exit_code == 0
    args = ["control", "--checkpoint", str(run), "--search", "ppo", "--ppo-steps", "64", "--ppo-envs", "8",
            "--targets", "000,012", "--fit-episodes", "0-1", "--test-episodes", "1000-1031", "--every", "3",
            "--interface", "noise", "--noise-space", "continuous", "--warm-start", "cem", "--population", "4",
            "--elites", "2", "--iterations", "1"]
    tables = []
    for out in ("a", "b"):
        result = runner.invoke(app, [*args, "--out", str(tmp_path / out)])
        assert result.exit_code == 0, result.output
        name = "avoiding_control-fm-s0-ppo-every3-via-noise-continuous-fit0-1.parquet"
        table, meta = read_table(tmp_path / out / name)
        tables.append(table)
    assert tables[0].equals(tables[1])
    t = tables[0]
    assert (t.schedule == "closed loop").all() and (t.interface == "noise").all()
    assert [len(h) for h in t.test_hits] == [32, 32] and t.test_success.tolist() == [float(np.mean(h)) for h in
                                                                                    t.test_hits]
    both = runner.invoke(app, [*args[:-10], "--interface", "both", "--out", str(tmp_path / "c")])
    assert both.exit_code == 1 and both.output.count("error:") == 1
    # another learning rate is another search: its own table and search label, reported beside the default's
    slower = runner.invoke(app, [*args, "--ppo-lr", "1e-4", "--out", str(tmp_path / "a")])
    assert slower.exit_code == 0, slower.output
    name = "avoiding_control-fm-s0-ppo-lr0.0001-every3-via-noise-continuous-fit0-1.parquet"
    lr, meta = read_table(tmp_path / "a" / name)
    assert meta["ppo"]["learning_rate"] == 1e-4 and (lr.search == "ppo (warm start: cem, lr 0.0001)").all()
    from slfm_cli.report.loading import collect

    assert sorted(collect([tmp_path / "a"])["avoiding_control"].search.unique()) == [
        "ppo (warm start: cem)", "ppo (warm start: cem, lr 0.0001)"]
    for value in ("0", "nan", "2"):
        bad = runner.invoke(app, [*args, "--ppo-lr", value, "--out", str(tmp_path / "d")])
        assert bad.exit_code == 1 and "--ppo-lr must lie in (0, 1]" in bad.output and not (tmp_path / "d").exists()
    # a behaviour-cloning weight is another search too, and its runs are reproducible
    held = []
    for out in ("a", "e"):
        result = runner.invoke(app, [*args, "--ppo-bc", "1", "--out", str(tmp_path / out)])
        assert result.exit_code == 0, result.output
        held.append(read_table(tmp_path / out / "avoiding_control-fm-s0-ppo-bc1-every3-via-noise-continuous-fit0-1"
                                                 ".parquet"))
    assert held[0][0].equals(held[1][0]) and held[0][1]["ppo"]["bc_coef"] == 1.0
    assert (held[0][0].search == "ppo (warm start: cem, BC 1)").all()
    assert len(collect([tmp_path / "a"])["avoiding_control"].search.unique()) == 3
    for value in ("-1", "nan"):
        bad = runner.invoke(app, [*args, "--ppo-bc", value, "--out", str(tmp_path / "d")])
        assert bad.exit_code == 1 and "--ppo-bc must lie in [0, 1000]" in bad.output and not (tmp_path / "d").exists()


@pytest.mark.parametrize("discrete", [True, False])
def test_the_bc_term_pulls_each_ppo_step_towards_the_elites(discrete):
    pytest.importorskip("stable_baselines3", reason="the PPO selector needs the optional extra slfm[rl]")
    import gymnasium as gym
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    from protocols.selector_ppo import _add_bc_term

    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    act_space = gym.spaces.Discrete(4) if discrete else gym.spaces.Box(-3, 3, (2,), np.float32)
    obs = np.linspace(-1, 1, 30, dtype=np.float32).reshape(10, 3)
    elite_vector = np.tile(np.array([1.5, -0.5], np.float32), (10, 1))
    actions = np.where(obs[:, 0] > 0, 3, 1) if discrete else elite_vector

    def fitted(coef: float):
        torch.manual_seed(0)  # the same initial weights for every copy; tests may touch the global RNG
        policy = ActorCriticPolicy(obs_space, act_space, lambda _: 1e-2)
        model = type("Model", (), {"policy": policy, "batch_size": 8})()
        if coef:
            _add_bc_term(model, obs, actions, coef, seed=3)
        nll = []
        for _ in range(100):
            policy.optimizer.zero_grad()  # no PPO gradient: each step is the BC term's alone
            policy.optimizer.step()
            with torch.no_grad():
                nll.append(float(-policy.get_distribution(torch.as_tensor(obs)).log_prob(
                    torch.as_tensor(actions)).mean()))
        return nll, [p.detach().clone() for p in policy.parameters()]

    (nll, weights), (again, same), (plain, _) = fitted(1.0), fitted(1.0), fitted(0.0)
    assert nll[-1] < nll[0] - 0.5 and plain[-1] == plain[0]  # the term moves the actor; without it nothing does
    assert nll == again and all(torch.equal(a, b) for a, b in zip(weights, same, strict=True))  # keyed minibatches
