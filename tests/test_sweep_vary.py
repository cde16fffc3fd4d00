"""`slfm sweep --vary`: one setting changed per job from the base preset, checked before any job runs."""

from __future__ import annotations

import pytest
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.config import ConfigError
from slfm_cli.sweep import parse_vary

runner = CliRunner()


def test_parse_vary_gives_one_override_per_value():
    assert parse_vary(["model.n_handles=2,4,8", "loss.alpha=0, 0.1"]) == [
        "model.n_handles=2", "model.n_handles=4", "model.n_handles=8", "loss.alpha=0", "loss.alpha=0.1"]
    assert parse_vary([]) == []


@pytest.mark.parametrize(("items", "needle"), [
    (["n_handles=2,4"], "section.key"), (["model.n_handles"], "section.key"), (["model.n_handles="], "section.key"),
    (["model.n_handles=2,,4"], "distinct and non-empty"), (["model.n_handles=2,2"], "distinct"),
    (["model.n_handles=2", "model.n_handles=4"], "twice"),
])
def test_parse_vary_refuses(items, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_vary(items)


def sweep(tmp_path, *args):
    return runner.invoke(app, ["sweep", "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "res"),
                               "--methods", "slfm", "--seeds", "0,1", "--preset", "cpu", "--no-report", *args])


def test_every_job_changes_one_setting_from_the_base_preset(tmp_path, sweep_jobs):
    result = sweep(tmp_path, "--set", "env.backend=pointmass", "--vary", "model.n_handles=2,8", "--vary",
                   "loss.alpha=0,0.1")
    assert result.exit_code == 0, result.output
    assert len(sweep_jobs) == 4 * 2  # four values x two seeds
    settings = {}
    for job in sweep_jobs:
        varied = [item for item in job.overrides if item != "env.backend=pointmass"]
        assert len(varied) == 1 and job.preset == "cpu" and "env.backend=pointmass" in job.overrides
        assert job.run_dir == tmp_path / "runs" / varied[0] / f"slfm-s{job.seed}"
        assert job.results == tmp_path / "res" / varied[0]
        settings.setdefault(varied[0], set()).add(job.seed)
    assert settings == {"model.n_handles=2": {0, 1}, "model.n_handles=8": {0, 1}, "loss.alpha=0": {0, 1},
                        "loss.alpha=0.1": {0, 1}}


@pytest.mark.parametrize(("args", "needle"), [
    (["--vary", "model.no_such_key=1,2"], "no_such_key"),
    (["--vary", "model.n_handles=4,0"], "n_handles"),
    (["--vary", "loss.alpha=0.1,2"], "alpha"),
    (["--set", "loss.alpha=0.1", "--vary", "loss.alpha=0,0.5"], "both name loss.alpha"),
])
def test_unknown_keys_and_bad_values_are_refused_before_any_job(tmp_path, sweep_jobs, args, needle):
    single_error(sweep(tmp_path, *args), needle)
    assert sweep_jobs == [] and not (tmp_path / "runs").exists()


def test_sampler_steps_deploy_the_base_run_without_retraining(tmp_path, sweep_jobs):
    result = sweep(tmp_path, "--vary", "model.n_steps=2,20", "--vary", "loss.alpha=0", "--intervene-states", "5")
    assert result.exit_code == 0, result.output
    deploy_jobs = [job for job in sweep_jobs if job.deploy_steps]
    assert len(deploy_jobs) == 2 and len(sweep_jobs) == 4  # one deployment job per seed; alpha trains its own runs
    for job in deploy_jobs:
        assert job.deploy_steps == (2, 20) and job.overrides == () and job.intervene_states == 0
        assert job.run_dir == tmp_path / "runs" / f"slfm-s{job.seed}"  # the base run, not a retrained one
        (train, _), *deploys = job.steps()
        assert "train" in train and "--resume" in train and not any("n_steps" in a for a in train)
        for (cmd, table), n in zip(deploys, (2, 20), strict=True):
            assert cmd[cmd.index("--steps") + 1] == str(n) and "intervene" not in cmd
            assert cmd[cmd.index("--out") + 1] == str(tmp_path / "res" / f"model.n_steps={n}")
            name = f"avoiding_episodes-slfm-s{job.seed}-steps{n}.parquet"
            assert table == tmp_path / "res" / f"model.n_steps={n}" / name
    single_error(sweep(tmp_path, "--vary", "model.n_steps=0,5"), "n_steps")
    single_error(sweep(tmp_path / "again", "--vary", "model.n_steps=5,10"), "the base runs' own")  # cpu's 10 steps
    assert not (tmp_path / "again").exists()
