"""Methods as plugins: one registry read through `slfm.methods` entry points, slfm's own methods
included; the example plugin through the commands; a bad plugin refused with one error line that
names its package and entry point."""

from __future__ import annotations

import importlib.metadata
import tomllib

import pandas as pd
import pytest
from cli_errors import single_error
from plugins import (
    EXAMPLE_METHOD,
    EXAMPLE_PACKAGE,
    EXAMPLE_TARGET,
    ROOT,
    example_registered,
    write_distribution,
)
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import methods
from slfm_cli.core.policy import FMPolicy

runner = CliRunner()
TINY_TRAIN = ["--task", "avoiding", "--seed", "0", "--epochs", "2", "--no-progress", "--set", "model.width=16",
              "--set", "model.depth=1", "--set", "model.head_depth=0", "--set", "model.n_steps=2", "--set",
              "train.batch_size=256", "--set", "data.source=scripted", "--set", "data.n_demos=24", "--set",
              "env.backend=pointmass"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


# --- one registry: slfm's metadata, or the same table in code ------------------------------------

def test_the_projects_entry_points_are_the_builtin_table():
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][methods.GROUP]
    assert list(declared.items()) == list(methods.BUILTIN_METHODS.items())


def test_installed_metadata_and_the_source_tree_fallback_give_the_same_registry(tmp_path, monkeypatch):
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [])  # run from a source tree
    fallback = methods.discover()
    monkeypatch.undo()
    # slfm installed with this pyproject's entry points, and the code's table emptied: only the
    # metadata can supply the methods now
    write_distribution(tmp_path, "slfm", methods.BUILTIN_METHODS)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(methods, "BUILTIN_METHODS", {})
    installed = [e for e in methods.discover() if e.package == methods.PROJECT]
    assert installed == fallback
    assert [e.name for e in fallback] == ["slfm", "slfm-nolift", "fm", "cpd", "mm-fm", "modal-coupling", "z-field",
                                          "dp", "dp-ddpm", "dp-unet", "dp-unet-ddpm"]


def test_a_plugin_distribution_adds_a_method_after_the_builtins(tmp_path, monkeypatch):
    (tmp_path / "toy_method.py").write_text("from slfm_cli.core.policy import FMPolicy\n\n\n"
                                            "class Toy(FMPolicy):\n    label = 'Toy FM'\n")
    write_distribution(tmp_path, "slfm-toy", {"toy": "toy_method:Toy"})
    monkeypatch.syspath_prepend(str(tmp_path))
    assert methods.MethodEntry("toy", "toy_method:Toy", "slfm-toy") in methods.discover()
    names = methods.method_names()
    assert names[: len(methods.BUILTIN_METHODS)] == tuple(methods.BUILTIN_METHODS) and "toy" in names
    assert methods.checked_method("toy").__name__ == "Toy" and methods.label("toy") == "Toy FM"
    assert methods.label("bet") == "bet"  # a name nothing registers is shown as it is
    result = invoke("methods")
    assert result.exit_code == 0 and "toy\tslfm-toy\ttoy_method:Toy" in result.stdout.splitlines()


# --- the example plugin through train, deploy, intervene, report -----------------------------------

def test_the_example_plugin_trains_deploys_intervenes_and_reports(tmp_path):
    run, results = tmp_path / "run", tmp_path / "results"
    with example_registered(tmp_path / "site"):
        assert "\t".join([EXAMPLE_METHOD, EXAMPLE_PACKAGE, EXAMPLE_TARGET]) in invoke("methods").stdout
        result = invoke("train", "--method", EXAMPLE_METHOD, "--out", run, *TINY_TRAIN)
        assert result.exit_code == 0, result.output
        assert f"trained {EXAMPLE_METHOD} on avoiding" in result.stdout
        result = invoke("deploy", "--checkpoint", run, "--out", results, "--episodes", 4, "--no-progress")
        assert result.exit_code == 0, result.output
        result = invoke("intervene", "--checkpoint", run, "--out", results, "--no-progress", "--states", 2,
                        "--candidates", 4, "--chunk", 1, "--window", 2, "--entropy-threshold", 0)
        assert result.exit_code == 0, result.output
        episodes = pd.read_parquet(results / f"avoiding_episodes-{EXAMPLE_METHOD}-s0.parquet")
        assert len(episodes) == 4 and (episodes.method == EXAMPLE_METHOD).all()
        table = pd.read_parquet(next(results.glob(f"avoiding_interventions-{EXAMPLE_METHOD}-s0*.parquet")))
        assert set(table.intervention) == {"noise_resample", "same_noise"}  # FM's: the plugin has no handles
        result = invoke("report", results)
        assert result.exit_code == 0, result.output
        assert "| FM (source scale 0.5) |" in (results / "report.md").read_text()
    # without the plugin installed (uninstalled here by hiding its distribution: setup.sh installs it) its
    # checkpoint is refused with one line
    installed = methods.discover
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(methods, "discover", lambda: [e for e in installed() if e.package != EXAMPLE_PACKAGE])
        single_error(invoke("deploy", "--checkpoint", run, "--out", tmp_path / "r2", "--episodes", 2,
                            "--no-progress"), f"unknown method '{EXAMPLE_METHOD}'", str(run))


def test_sweep_accepts_a_plugin_method_and_checks_it_before_any_job(tmp_path, monkeypatch):
    (tmp_path / "sweep_bad_method.py").write_text(BAD_MODULES["own_random"])
    write_distribution(tmp_path, "slfm-bad", {"bad": "sweep_bad_method:Bad"})
    monkeypatch.syspath_prepend(str(tmp_path))
    line = single_error(invoke("sweep", "--task", "crossing", "--methods", "fm,bad", "--seeds", "0", "--runs",
                               tmp_path / "runs", "--results", tmp_path / "res"), "package 'slfm-bad'")
    assert "draws random numbers of its own" in line
    assert not (tmp_path / "runs" / "fm-s0").exists()  # refused before the first job


# --- bad plugins: one error line naming the package and the entry point ------------------------------

BAD_MODULES = {
    "import_error": "import slfm_no_such_module_anywhere\n",
    "not_a_method": "class Bad:\n    pass\n",
    "incomplete": ("from slfm_cli.core.method_contract import Method\n\n\n"
                   "class Bad(Method):\n    def loss(self, obs, a, draws, labels=None):\n        return None\n"),
    "own_random": ("import torch\n\nfrom slfm_cli.core.policy import FMPolicy\n\n\n"
                   "class Bad(FMPolicy):\n    def sample(self, obs, handle_u, eps, handle=None, return_path=False):\n"
                   "        return super().sample(obs, handle_u, torch.randn_like(eps), handle, return_path)\n"),
    "private_generator": ("import numpy as np\nimport torch\n\nfrom slfm_cli.core.policy import FMPolicy\n\n\n"
                          "class Bad(FMPolicy):\n    def sample(self, obs, handle_u, eps, handle=None, "
                          "return_path=False):\n        noise = torch.from_numpy(np.random.default_rng().normal("
                          "size=tuple(eps.shape))).float()\n"
                          "        return super().sample(obs, handle_u, noise, handle, return_path)\n"),
    "crashes": ("from slfm_cli.core.policy import FMPolicy\n\n\n"
                "class Bad(FMPolicy):\n    def loss(self, obs, a, draws, labels=None):\n"
                "        raise RuntimeError('shapes do not fit')\n"),
}
BAD_NEEDLES = {
    "import_error": "cannot be loaded: ModuleNotFoundError: No module named 'slfm_no_such_module_anywhere'",
    "not_a_method": "not a subclass of slfm_cli.core.method_contract.Method",
    "incomplete": "does not implement sample",
    "own_random": "draws random numbers of its own",
    "private_generator": "gives different results for the same draws",
    "crashes": "fails on a probe batch of 64 rows: RuntimeError: shapes do not fit",
}


@pytest.mark.parametrize("case", list(BAD_MODULES))
def test_a_bad_plugin_is_one_error_line_naming_its_package_and_entry_point(tmp_path, monkeypatch, case):
    module = f"slfm_bad_plugin_{case}"
    (tmp_path / f"{module}.py").write_text(BAD_MODULES[case])
    write_distribution(tmp_path, f"slfm-bad-{case}", {"bad": f"{module}:Bad"})
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "bad" in methods.method_names()  # listed from metadata alone, without importing it
    result = invoke("train", "--method", "bad", "--out", tmp_path / "run", *TINY_TRAIN)
    single_error(result, f"package 'slfm-bad-{case}'", f"entry point 'bad = {module}:Bad'", BAD_NEEDLES[case])
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_a_plugin_reusing_a_builtin_name_is_refused_and_the_others_still_work(tmp_path, monkeypatch):
    (tmp_path / "slfm_clashing_plugin.py").write_text("from slfm_cli.core.policy import FMPolicy\n\n\n"
                                                      "class Fm(FMPolicy):\n    pass\n")
    write_distribution(tmp_path, "slfm-clash", {"fm": "slfm_clashing_plugin:Fm"})
    monkeypatch.syspath_prepend(str(tmp_path))
    result = invoke("train", "--method", "fm", "--out", tmp_path / "run", *TINY_TRAIN)
    single_error(result, "package 'slfm-clash'", "entry point 'fm = slfm_clashing_plugin:Fm'",
                 "clashes with the built-in method 'fm'")
    assert methods.checked_method("slfm").__name__ == "SLFMPolicy"


def test_the_probe_puts_back_the_global_generators_a_bad_plugin_moved(tmp_path, monkeypatch):
    import torch

    module = "slfm_bad_plugin_restores"
    (tmp_path / f"{module}.py").write_text(BAD_MODULES["own_random"])
    write_distribution(tmp_path, "slfm-bad-restores", {"bad": f"{module}:Bad"})
    monkeypatch.syspath_prepend(str(tmp_path))
    state = torch.get_rng_state()
    with pytest.raises(methods.MethodError, match="draws random numbers of its own"):
        methods.checked_method("bad")
    assert torch.equal(torch.get_rng_state(), state)


def test_the_example_is_fm_from_a_narrower_source(tmp_path):
    import torch

    from slfm_cli.core.config import build

    with example_registered(tmp_path):
        policy = methods.build_policy(build("crossing", EXAMPLE_METHOD, 0, {}), 1, 2)
        fm = methods.build_policy(build("crossing", "fm", 0, {}), 1, 2)
    assert isinstance(policy, FMPolicy) and not policy.has_handles and policy.SOURCE_SCALE == 0.5
    obs, eps = torch.zeros(3, 1), torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
    torch.testing.assert_close(policy.sample(obs, torch.full((3,), 0.5), eps).source, 0.5 * eps, rtol=0, atol=0)
    torch.testing.assert_close(fm.sample(obs, torch.full((3,), 0.5), eps).source, eps, rtol=0, atol=0)
    declared = tomllib.loads((ROOT / "examples" / "slfm-noise-scaled" / "pyproject.toml").read_text())["project"]
    assert declared["name"] == EXAMPLE_PACKAGE and declared["entry-points"][methods.GROUP] == {
        EXAMPLE_METHOD: EXAMPLE_TARGET}
