"""Task registry: name -> task object (imported lazily, so `slfm --help` stays fast), and the loading of a
checkpoint checked against the task it names."""

from __future__ import annotations

import importlib
from pathlib import Path

from slfm_cli.core import checkpoint
from slfm_cli.core.config import ConfigError

TASKS = {"crossing": ("tasks.crossing", "CrossingTask"), "avoiding": ("tasks.avoiding_task", "AvoidingTask"),
         "pusht": ("tasks.pusht_task", "PushTTask")}


def get_task(name: str):
    if name not in TASKS:
        raise ConfigError(f"unknown task '{name}' (choose from {', '.join(TASKS)})")
    module, cls = TASKS[name]
    return getattr(importlib.import_module(module), cls)()


def load_checkpoint(path: Path, expect_task: str | None = None) -> checkpoint.Checkpoint:
    """`checkpoint.load`, then its stored observation and action sizes checked against the task its metadata
    names (an edited header would otherwise fail only inside a rollout, as a broadcasting error)."""
    ck = checkpoint.load(path, expect_task=expect_task)
    try:
        task = get_task(ck.cfg.task)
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
    return ck
