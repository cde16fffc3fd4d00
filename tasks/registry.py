"""The task registry: every `--task` name and the class behind it, read from the Python entry points of the
group `slfm.tasks` (the contract a class keeps: `slfm_cli.core.task_contract`), and the loading of a
checkpoint checked against the task it names.

slfm's own tasks are entry points of its pyproject.toml like any plugin's; a source tree run without
installing it has no such metadata, and then the same table is read from BUILTIN_TASKS (a test holds the two
equal). Discovery reads names only, so listing tasks imports none; a task's module is imported when the
task is used. A plugin that cannot be imported, is not a `Task`, misses what the contract needs or reuses a
registered name is refused with one error line naming its package and entry point.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import re
from pathlib import Path

from slfm_cli.core import checkpoint
from slfm_cli.core.config import ConfigError
from slfm_cli.core.entry_points import Entry, by_name, only_entry
from slfm_cli.core.entry_points import discover as discover_entries
from slfm_cli.core.task_contract import Task

GROUP = "slfm.tasks"
BUILTIN_TASKS = {
    "crossing": "tasks.crossing:CrossingTask",
    "avoiding": "tasks.avoiding_task:AvoidingTask",
    "pusht": "tasks.pusht_task:PushTTask",
    "kitchen": "tasks.kitchen_task:KitchenTask",
    "gym": "tasks.gym_task:GymTask",
}
NAME = re.compile(r"[a-z][a-z0-9_]*")  # a task name is part of table kinds (`NAME_episodes`) and file names


class TaskError(ConfigError):
    """A task that is not registered, or a registered one that breaks the contract."""


TaskEntry = Entry  # one entry point of GROUP


def discover() -> list[TaskEntry]:
    """Every entry point of GROUP on this interpreter's path; slfm's own from BUILTIN_TASKS where its
    metadata declares none."""
    return discover_entries(GROUP, BUILTIN_TASKS)


def _entries() -> dict[str, list[TaskEntry]]:
    return by_name(discover())


def task_names() -> tuple[str, ...]:
    """The registered names: slfm's own in the order of its table, then the plugins' by name."""
    entries = _entries()
    own = [n for n in BUILTIN_TASKS if n in entries]
    return (*own, *sorted(n for n in entries if n not in own))


def entry_of(name: str) -> TaskEntry:
    return only_entry("task", name, _entries().get(name, []), GROUP, task_names(), TaskError)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


@functools.cache
def _load(entry: TaskEntry) -> Task:
    if not NAME.fullmatch(entry.name):
        raise TaskError(f"task '{entry.name}' ({entry.where}): a task name is lower-case letters, digits and '_', "
                        "starting with a letter (it names tables and files)")
    module_name, _, attr = entry.target.partition(":")
    try:
        obj = importlib.import_module(module_name.strip())
        for part in attr.strip().split(".") if attr.strip() else []:
            obj = getattr(obj, part)
        task = obj() if isinstance(obj, type) else None
    except Exception as exc:  # a plugin's import or constructor may raise anything; it becomes one line
        raise TaskError(f"task '{entry.name}' ({entry.where}) cannot be loaded: {_first_line(exc)}") from None
    if not isinstance(task, Task):
        raise TaskError(f"task '{entry.name}' ({entry.where}) is {obj!r}, not a subclass of "
                        "slfm_cli.core.task_contract.Task")
    problems = []
    if task.name != entry.name:
        problems.append(f"its name is '{task.name}'")
    sized_by_config = type(task).configure is not Task.configure  # its sizes are bound from a run config
    for attr_name in ("obs_dim", "act_dim"):
        value = getattr(task, attr_name, None)
        if not isinstance(value, int) or isinstance(value, bool) or value < (0 if sized_by_config else 1):
            problems.append(f"{attr_name} must be a positive integer, got {value!r}")
    if type(task).dataset is Task.dataset:
        problems.append("it does not implement dataset")
    if task.simulated and type(task).evaluation is Task.evaluation:
        problems.append("it is simulated but does not implement evaluation")
    if problems:
        raise TaskError(f"task '{entry.name}' ({entry.where}) breaks the task contract: {'; '.join(problems)} "
                        "(see slfm_cli.core.task_contract)")
    return task


def get_task(name: str) -> Task:
    """The task registered under name, imported and checked against the contract's interface."""
    return _load(entry_of(name))


def load_checkpoint(path: Path, expect_task: str | None = None) -> checkpoint.Checkpoint:
    """`checkpoint.load`, then its stored observation and action sizes checked against the task its metadata
    names (an edited header would otherwise fail only inside a rollout, as a broadcasting error); torch's
    threads are then chosen for its network (slfm_cli.core.threads: one for a small one)."""
    from slfm_cli.core.threads import use_threads

    ck = checkpoint.load(path, expect_task=expect_task)
    try:
        task = get_task(ck.cfg.task).configure(ck.cfg)
    except ConfigError as exc:
        raise checkpoint.CheckpointError(f"checkpoint {checkpoint.model_path(path)}: {exc}") from None
    want = {"obs_dim": (ck.cfg.data.obs_history, task.obs_dim, "obs_history"),
            "act_dim": (ck.cfg.data.action_chunk, task.act_dim, "action_chunk")}
    for key, (frames, size, name) in want.items():
        if ck.meta[key] != frames * size:
            raise checkpoint.CheckpointError(
                f"checkpoint {checkpoint.model_path(path)} does not fit the task its metadata names: {key} is "
                f"{ck.meta[key]}, but task '{ck.cfg.task}' has {frames * size} ({key.split('_')[0]} size {size} x "
                f"{name} {frames})")
    use_threads(ck.cfg.train.threads, ck.policy)
    return ck
