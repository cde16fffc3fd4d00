"""`slfm sweep` (slfm_cli/sweep.py) against hostile input: `--vary` values that would name folders outside
--runs / --results, spellings of one value, non-decimal integers, and a plugin upgraded under a finished
sweep (its tables record the method's code, and the skip rule reads them)."""

from __future__ import annotations

import os

import pytest
from cli_errors import single_error
from plugins import write_distribution
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import methods
from slfm_cli.core.tables import read_table
from slfm_cli.sweep import parse_vary

runner = CliRunner()


def sweep(tmp_path, *args):
    return runner.invoke(app, ["sweep", "--task", "crossing", "--runs", str(tmp_path / "out" / "runs"), "--results",
                               str(tmp_path / "out" / "res"), "--methods", "fm", "--seeds", "0", "--no-report", *args])


@pytest.mark.parametrize("vary", ["data.source=../../../ESC", "data.variant=../../../X", "data.variant=a/b",
                                  "data.variant=..", "model.source=.hidden"])
def test_vary_values_that_would_name_other_folders_are_refused_before_any_job(tmp_path, sweep_jobs, vary):
    single_error(sweep(tmp_path, "--vary", vary), "cannot name the folders")
    assert sweep_jobs == [] and not (tmp_path / "out").exists() and not (tmp_path / "ESC").exists()
    assert not (tmp_path / "X").exists()


def test_two_spellings_of_one_value_are_refused_up_front(tmp_path, sweep_jobs):
    single_error(sweep(tmp_path, "--vary", "loss.alpha=0.1,0.10"), "'0.1' and '0.10' are both 0.1")
    single_error(sweep(tmp_path, "--vary", "model.n_steps=10,0x0A"), "are both 10")
    assert sweep_jobs == []


@pytest.mark.parametrize(("text", "steps"), [("0x0C", 12), ("0o7", 7)])
def test_integer_literals_vary_the_deployment_they_name(tmp_path, sweep_jobs, text, steps):
    result = sweep(tmp_path, "--vary", f"model.n_steps={text}")
    assert result.exit_code == 0, result.output
    (job,) = sweep_jobs
    assert job.deploy_steps == (steps,)
    assert (tmp_path / "out" / "res" / f"model.n_steps={steps}").is_dir()


def test_values_are_written_one_way():
    assert parse_vary(["loss.alpha=0.10,1e-3", "model.n_handles=0x04", "train.ema_decay=0"]) == [
        "loss.alpha=0.1", "loss.alpha=0.001", "model.n_handles=4", "train.ema_decay=0"]


VERSION_1 = ("from slfm_cli.core.policy import FMPolicy, SourceParams\n\n\n"
             "class Scaled(FMPolicy):\n    label = 'Scaled FM'\n    SOURCE_SCALE = 1.0\n\n"
             "    def source(self, h):\n"
             "        src = super().source(h)\n"
             "        return SourceParams(logits=src.logits, mu=src.mu, sigma=src.sigma * self.SOURCE_SCALE, "
             "tau=src.tau)\n")


def test_an_upgraded_plugin_is_redeployed(tmp_path, monkeypatch):
    module = "slfm_sweep_upgraded_plugin"
    (tmp_path / f"{module}.py").write_text(VERSION_1)
    write_distribution(tmp_path, "slfm-upgraded", {"scaled": f"{module}:Scaled"})
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}:{os.environ.get('PYTHONPATH', '')}")
    args = ["sweep", "--task", "crossing", "--methods", "scaled", "--seeds", "0", "--runs", str(tmp_path / "runs"),
            "--results", str(tmp_path / "res"), "--set", "train.epochs=1", "--set", "data.n_samples=64", "--set",
            "model.width=16", "--no-report", "--workers", "1"]
    table = tmp_path / "res" / "crossing_samples-scaled-s0.parquet"
    assert runner.invoke(app, args).exit_code == 0
    first, meta = read_table(table)
    assert meta["method_source"]["package"] == "slfm-upgraded" and meta["method_source"]["version"] == "0.1.0"
    assert runner.invoke(app, args).exit_code == 0 and read_table(table)[1]["deployment"] == meta["deployment"]
    (tmp_path / f"{module}.py").write_text(VERSION_1.replace("SOURCE_SCALE = 1.0", "SOURCE_SCALE = 0.5"))
    methods._source.cache_clear()
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    again, new_meta = read_table(table)
    assert new_meta["deployment"] != meta["deployment"]  # redeployed, from the same checkpoint
    assert new_meta["method_source"]["source_sha256"] != meta["method_source"]["source_sha256"]
    assert not again.equals(first)
