"""Free deployment in Avoiding: protocols.deploy's tables and `slfm deploy/report --task avoiding`."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from cli_errors import single_error
from tiny import AVOIDING as TINY
from typer.testing import CliRunner

from protocols.deploy import deploy
from slfm_cli.cli import app
from slfm_cli.core import checkpoint
from slfm_cli.core.config import build
from slfm_cli.core.provenance import PACKAGES
from slfm_cli.core.train import train
from tasks.avoiding import SUCCESS_Y, label_route
from tasks.avoiding_pointmass import PointMassPhysics
from tasks.avoiding_task import AvoidingTask
from tasks.registry import get_task

N_EPISODES = 8
EPISODE_COLUMNS = {"method", "seed", "episode", "success", "collision", "steps", "route", "handles", "n_calls"}
TIMING_KEYS = {"total_s", "policy_s", "env_s", "other_s", "env_steps", "policy_calls", "batched"}
runner = CliRunner()
TASK = AvoidingTask()


def deploy_avoiding(ck, seed, n, physics, **kw):
    """Free deployment on an Avoiding physics, as `slfm deploy` runs it."""
    return deploy(ck, TASK, TASK.on_physics(physics), seed, n, **kw)


def train_tiny(task_name, method, out, overrides):
    task = get_task(task_name)
    cfg = task.resolve(build(task_name, method, 0, task.defaults(), overrides=overrides), None)
    train(cfg, task.dataset(cfg, None), out, progress=False)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("deploy")
    return {
        "slfm": train_tiny("avoiding", "slfm", root / "slfm", TINY),
        "fm": train_tiny("avoiding", "fm", root / "fm", TINY),
        "crossing": train_tiny("crossing", "slfm", root / "crossing", {
            "model": {"width": 16, "depth": 1, "head_depth": 0}, "data": {"n_samples": 64},
            "train": {"epochs": 1, "batch_size": 64}}),
    }


@pytest.fixture(scope="module")
def deployed(runs):
    ck = checkpoint.load(runs["slfm"])
    return ck, deploy_avoiding(ck, 0, N_EPISODES, PointMassPhysics(), progress=False)


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.mark.parametrize("method", ["slfm", "fm"])
def test_one_row_per_episode(runs, method):
    ck = checkpoint.load(runs[method])
    episodes, steps, timing = deploy_avoiding(ck, 0, N_EPISODES, PointMassPhysics(), progress=False)
    assert EPISODE_COLUMNS <= set(episodes.columns)
    assert len(episodes) == N_EPISODES
    assert episodes.episode.tolist() == list(range(N_EPISODES))
    assert (episodes.method == method).all() and (episodes.seed == 0).all()
    K = ck.policy.n_handles
    for row in episodes.itertuples():
        assert re.fullmatch(r"[0-9-]{3}", row.route)
        assert row.route[0] in "01-" and row.route[1] in "012-" and row.route[2] in "0123-"
        assert len(row.handles) == row.n_calls >= 1
        assert ((np.asarray(row.handles) >= 0) & (np.asarray(row.handles) < K)).all()
        assert 1 <= row.steps <= 250
        assert not (row.success and row.collision)
    assert TIMING_KEYS <= set(timing)
    assert timing["env_steps"] == episodes.steps.sum()
    assert timing["policy_calls"] == episodes.n_calls.sum()
    assert min(timing["total_s"], timing["policy_s"], timing["env_s"]) >= 0


def test_steps_table_matches_episodes(deployed):
    _, (episodes, steps, _) = deployed
    assert steps is not None and {"episode", "step", "x", "y", "des_x", "des_y"} <= set(steps.columns)
    by_episode = steps.groupby("episode")
    assert (by_episode.step.max().reindex(episodes.episode).to_numpy() == episodes.steps.to_numpy()).all()
    for e, g in by_episode:
        row = episodes.set_index("episode").loc[e]
        assert g.step.tolist() == list(range(1, int(row.steps) + 1))  # one row per control step
        assert label_route(g[["x", "y"]].to_numpy()) == row.route
        assert (g.y.iloc[-1] > SUCCESS_Y) == row.success or row.collision


def _plain(episodes: pd.DataFrame) -> pd.DataFrame:
    return episodes.assign(handles=episodes.handles.map(list))


def test_deploy_is_repeatable(runs, deployed):
    ck, (episodes, steps, _) = deployed
    episodes2, steps2, _ = deploy_avoiding(checkpoint.load(runs["slfm"]), 0, N_EPISODES, PointMassPhysics(),
                                           progress=False)
    pd.testing.assert_frame_equal(_plain(episodes), _plain(episodes2))
    pd.testing.assert_frame_equal(steps, steps2)
    other, _, _ = deploy_avoiding(ck, 1, N_EPISODES, PointMassPhysics(), progress=False, keep_trajectories=False)
    assert (other.eval_seed == 1).all()
    assert not _plain(other).drop(columns="eval_seed").equals(_plain(episodes).drop(columns="eval_seed"))


def test_deploy_refuses_another_backend_unless_asked(runs, tmp_path):
    assert checkpoint.load(runs["slfm"]).cfg.env.backend == "pointmass"  # scripted data: the point mass
    result = invoke("deploy", "--checkpoint", runs["slfm"], "--out", tmp_path / "o", "--episodes", 2,
                    "--backend", "d3il", "--no-progress")
    single_error(result, "trained on the pointmass backend", "--allow-backend-change")
    assert not (tmp_path / "o").exists()
    from tasks.data_root import d3il_models_dir

    if not d3il_models_dir().is_dir():
        pytest.skip("D3IL model files not found: the flagged cross-backend deployment needs them")
    result = invoke("deploy", "--checkpoint", runs["slfm"], "--out", tmp_path / "o", "--episodes", 2,
                    "--backend", "d3il", "--allow-backend-change", "--no-trajectories", "--no-progress")
    assert result.exit_code == 0, result.output
    table = pd.read_parquet(tmp_path / "o" / "avoiding_episodes-slfm-s0-on-d3il.parquet")
    assert (table.backend == "d3il").all() and (table.l3_radius == 0.025).all()


def test_cli_deploy_and_report(runs, tmp_path):
    results = tmp_path / "results"
    result = invoke("deploy", "--checkpoint", runs["slfm"], "--out", results, "--task", "avoiding",
                    "--episodes", N_EPISODES, "--no-progress")
    assert result.exit_code == 0, result.output
    path = results / "avoiding_episodes-slfm-s0.parquet"
    assert path.exists() and (results / "avoiding_steps-slfm-s0.parquet").exists()
    meta = json.loads(pq.read_schema(path).metadata[b"slfm"])
    assert meta["kind"] == "avoiding_episodes"
    assert meta["config"] == json.loads(checkpoint.load(runs["slfm"]).cfg.to_json())
    assert isinstance(meta["commit"], str) and meta["commit"]
    assert set(meta["versions"]) == set(PACKAGES)
    assert TIMING_KEYS <= set(meta["timing"])
    table = pd.read_parquet(path)
    assert len(table) == N_EPISODES

    report = invoke("report", results)
    assert report.exit_code == 0, report.output
    assert "## D3IL Avoiding results" in report.output
    line = next(x for x in report.output.splitlines() if x.startswith("| SL-FM |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == f"1 x {N_EPISODES}"
    assert cells[-2:] == ["0.825", "0.921"]
    assert float(cells[2]) == pytest.approx(table.success.mean(), abs=5e-4)
    assert (results / "avoiding_rollouts.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (results / "report.md").read_text() in report.output


def test_cli_deploy_refuses_a_crossing_checkpoint(runs, tmp_path):
    result = invoke("deploy", "--checkpoint", runs["crossing"], "--out", tmp_path, "--task", "avoiding",
                    "--episodes", 4, "--no-progress")
    single_error(result, "crossing", "avoiding")
    assert not list(tmp_path.glob("*.parquet"))


def test_deploy_with_other_sampler_steps_tags_and_records_them(runs, tmp_path):
    ck = checkpoint.load(runs["fm"])
    trained = ck.cfg.model.n_steps
    other = checkpoint.with_sampler_steps(ck, trained + 3)
    assert other.cfg.model.n_steps == trained + 3 and other.policy.cfg.model.n_steps == trained + 3
    assert checkpoint.with_sampler_steps(ck, trained) is ck
    for a, b in zip(ck.policy.state_dict().values(), other.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)  # the same weights
    result = invoke("deploy", "--checkpoint", runs["fm"], "--out", tmp_path, "--episodes", 4, "--steps",
                    trained + 3, "--no-progress")
    assert result.exit_code == 0, result.output
    table = tmp_path / f"avoiding_episodes-fm-s0-steps{trained + 3}.parquet"
    meta = json.loads(pq.read_schema(table).metadata[b"slfm"])
    assert meta["config"]["model"]["n_steps"] == trained + 3
    result = invoke("deploy", "--checkpoint", runs["fm"], "--out", tmp_path, "--episodes", 4, "--steps", trained,
                    "--no-progress")
    assert result.exit_code == 0 and (tmp_path / "avoiding_episodes-fm-s0.parquet").is_file()
    single_error(invoke("deploy", "--checkpoint", runs["fm"], "--out", tmp_path / "x", "--steps", 0), "--steps")
