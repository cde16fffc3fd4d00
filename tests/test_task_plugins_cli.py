"""Tasks as plugins through the commands: the example task plugin (examples/slfm-forks, installed by
scripts/setup.sh) through train, deploy, intervene, control and report, and D4RL Kitchen through train,
deploy (500 steps), intervene and report on the Minari dataset the tests record, each exactly as a user
types it."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.report.loading import collect
from slfm_cli.report.scorecard import load_claims, score
from tasks.registry import task_names

runner = CliRunner()
TINY = ["--seed", "0", "--epochs", "2", "--no-progress", "--set", "model.width=16", "--set", "model.depth=1",
        "--set", "model.head_depth=0", "--set", "model.n_steps=2", "--set", "train.batch_size=256"]


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


def test_the_example_task_plugin_runs_through_every_command(tmp_path):
    if "forks" not in task_names():
        pytest.fail("the example task plugin is not installed: scripts/setup.sh installs examples/slfm-forks")
    run, results = tmp_path / "run", tmp_path / "results"
    assert "forks" in invoke("tasks").stdout
    invoke("train", "--task", "forks", "--method", "slfm", "--out", run, *TINY)
    assert "episodes: success" in invoke("deploy", "--checkpoint", run, "--out", results, "--episodes", 4,
                                         "--no-progress").stdout
    invoke("intervene", "--checkpoint", run, "--out", results, "--no-progress", "--states", 2, "--candidates", 4,
           "--chunk", 1, "--window", 2, "--entropy-threshold", 0)
    invoke("control", "--checkpoint", run, "--out", results, "--targets", "all", "--slots", 2, "--every", 3,
           "--fit-episodes", "0-0", "--test-episodes", "1000-1031")
    episodes = pd.read_parquet(results / "forks_episodes-slfm-s0.parquet")
    assert len(episodes) == 4 and set(episodes.fork) <= {"left", "middle", "right", "none"}
    pairs = pd.read_parquet(next(results.glob("forks_interventions-slfm-s0*.parquet")))
    assert {"change_handle", "same_handle", "same_handle_new_noise"} <= set(pairs.intervention)
    control = pd.read_parquet(next(results.glob("forks_control-slfm-s0*.parquet")))
    assert {"left", "middle", "right"} <= set(control.target)
    invoke("report", results)
    text = (results / "report.md").read_text()
    for section in ("## Forks (example plugin): free deployment",
                    "## Forks (example plugin): same-prefix interventions",
                    "## Route control through the handle (Forks (example plugin))"):
        assert section in text


def test_replay_is_the_tasks_and_refused_with_one_line_where_it_means_nothing(tmp_path):
    from cli_errors import single_error

    single_error(runner.invoke(app, ["replay", "--task", "forks", "--demos", "--out", str(tmp_path / "o")]),
                 "task 'forks' has no open-loop replay")
    single_error(runner.invoke(app, ["replay", "--task", "pusht", "--demos", "--backend", "d3il",
                                     "--out", str(tmp_path / "o")]), "task 'pusht' has no open-loop replay")


def test_kitchen_trains_deploys_500_steps_intervenes_and_reports(tmp_path):
    pytest.importorskip("gymnasium_robotics", reason="the kitchen extra is not installed: pip install -e '.[kitchen]'")
    from kitchen_dataset import DATASET_ID, record_kitchen_dataset

    root = tmp_path / "data"
    record_kitchen_dataset(root, n_demos=2)
    run, results = tmp_path / "run", tmp_path / "results"
    invoke("train", "--task", "kitchen", "--method", "slfm", "--out", run, "--data", root,
           "--set", f"data.variant={DATASET_ID}", *TINY)
    invoke("deploy", "--checkpoint", run, "--out", results, "--episodes", 2, "--no-progress", "--data", root)
    episodes = pd.read_parquet(results / "kitchen_episodes-slfm-s0.parquet")
    assert len(episodes) == 2 and ((episodes.steps == 500) | (episodes.completed == 7)).all()
    invoke("intervene", "--checkpoint", run, "--out", results, "--no-progress", "--states", 1, "--candidates", 2,
           "--chunk", 1, "--window", 2, "--entropy-threshold", 0, "--pairs", "0-1", "--data", root)
    pairs = pd.read_parquet(next(results.glob("kitchen_interventions-slfm-s0*.parquet")))
    assert "change_handle" in set(pairs.intervention) and {"next_a", "next_b"} <= set(pairs.columns)
    invoke("report", results)
    text = (results / "report.md").read_text()
    assert "## D4RL Kitchen: completion (500-step rollouts)" in text
    assert list(results.glob("kitchen_handles_slfm_*.png")), "the handle/subtask heat map is missing"
    # trained on the test-built data, not a D4RL dataset: the paper's Kitchen claim stays unmeasured; the same
    # rows labelled as trained on D4RL's partial-v2, beside FM rows one subtask worse, are scored
    tables = collect([results])
    assert set(tables["kitchen_episodes"].data_variant) == {DATASET_ID}
    kitchen = [c for c in load_claims() if c.id == "kitchen"]
    row = score(tables, kitchen).iloc[0]
    assert row.verdict.startswith("not measured: dataset not present")
    episodes = tables["kitchen_episodes"].assign(data_source="real", data_variant="partial")
    both = {"kitchen_episodes": pd.concat([episodes, episodes.assign(method="fm", completed=episodes.completed - 1)])}
    scored = score(both, kitchen)
    assert len(scored) == 1 and scored.setting.iloc[0].startswith("Kitchen `partial`")
    assert scored.ours.iloc[0].startswith("+1.000") and scored.verdict.iloc[0] == "reproduced"
