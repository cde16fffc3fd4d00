"""The task registry (tasks/registry.py): every `--task` name from the `slfm.tasks` entry points, and a bad task
plugin refused with one error line naming its package and entry point."""

from __future__ import annotations

import importlib.metadata
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core.entry_points import PROJECT
from tasks import registry


def install(root: Path, package: str, entry_points: dict[str, str], module: str = "", source: str = "") -> None:
    """An installed distribution `package` declaring `entry_points` in the slfm.tasks group (and a module)."""
    info = root / f"{package.replace('-', '_')}-0.1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text(f"[{registry.GROUP}]\n" + "".join(f"{n} = {t}\n"
                                                                              for n, t in entry_points.items()))
    if module:
        (root / f"{module}.py").write_text(textwrap.dedent(source))


GOOD = """
    import numpy as np
    from slfm_cli.core.data import Dataset
    from slfm_cli.core.task_contract import Task

    class Lines(Task):
        name = "lines"
        obs_dim, act_dim, simulated = 1, 2, False

        def dataset(self, cfg, data_root):
            return Dataset(obs=np.zeros((8, 1)), actions=np.ones((8, 2)))

    class Renamed(Lines):
        name = "other"

    class Shapeless(Lines):
        name = "shapeless"
        obs_dim = 0

    class Hollow(Task):
        name = "hollow"
        obs_dim, act_dim = 1, 1

    def not_a_class():
        return 1
"""


def test_the_projects_entry_points_are_the_builtin_table():
    found = {ep.name: ep.value for ep in importlib.metadata.entry_points(group=registry.GROUP)
             if ep.dist is not None and ep.dist.name == PROJECT}
    assert found == registry.BUILTIN_TASKS
    assert registry.task_names()[:3] == ("crossing", "avoiding", "pusht")


def test_a_plugin_distribution_adds_a_task_after_the_builtins(tmp_path, monkeypatch):
    install(tmp_path, "slfm-lines", {"lines": "slfm_lines_task:Lines"}, "slfm_lines_task", GOOD)
    monkeypatch.syspath_prepend(str(tmp_path))
    assert registry.task_names()[:3] == ("crossing", "avoiding", "pusht") and "lines" in registry.task_names()
    assert registry.get_task("lines").name == "lines"
    result = CliRunner().invoke(app, ["train", "--task", "lines", "--epochs", "1", "--out", str(tmp_path / "run"),
                                      "--set", "model.width=8", "--set", "model.depth=1", "--no-progress"])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("target,needle", [
    ("slfm_bad_task:Missing", "cannot be loaded: AttributeError"),
    ("no_such_module_here:Lines", "cannot be loaded: ModuleNotFoundError"),
    ("slfm_bad_task:not_a_class", "not a subclass of slfm_cli.core.task_contract.Task"),
    ("slfm_bad_task:Renamed", "its name is 'other'"),
    ("slfm_bad_task:Shapeless", "obs_dim must be a positive integer"),
    ("slfm_bad_task:Hollow", "does not implement dataset"),
])
def test_a_bad_task_plugin_is_one_error_line_naming_its_package_and_entry_point(tmp_path, monkeypatch, target,
                                                                                 needle):
    name = {"Renamed": "renamed", "Shapeless": "shapeless", "Hollow": "hollow"}.get(target.split(":")[1], "broken")
    install(tmp_path, "slfm-bad", {name: target}, "slfm_bad_task", GOOD)
    monkeypatch.syspath_prepend(str(tmp_path))
    result = CliRunner().invoke(app, ["train", "--task", name, "--out", str(tmp_path / "run")])
    assert result.exit_code == 1 and result.output.count("error:") == 1 and len(result.output.splitlines()) == 1
    assert f"package 'slfm-bad', entry point '{name} = {target}'" in result.output and needle in result.output


@pytest.mark.parametrize("name", ["Bad/Name", "../esc", "9lives"])
def test_a_task_name_that_cannot_name_tables_is_refused(tmp_path, monkeypatch, name):
    install(tmp_path, "slfm-odd", {name: "slfm_odd_task:Lines"}, "slfm_odd_task", GOOD)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(registry.TaskError, match="lower-case letters, digits and '_'"):
        registry.get_task(name)


def test_a_plugin_reusing_a_builtin_name_is_refused(tmp_path, monkeypatch):
    install(tmp_path, "slfm-clash", {"pusht": "slfm_clash_task:Lines"}, "slfm_clash_task", GOOD)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(registry.TaskError, match="clashes with the built-in task 'pusht'"):
        registry.get_task("pusht")
    assert registry.get_task("avoiding").name == "avoiding"
