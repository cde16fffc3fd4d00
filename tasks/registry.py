"""Task registry: name -> task object (imported lazily, so `slfm --help` stays fast)."""

from __future__ import annotations

import importlib

from slfm_cli.core.config import ConfigError

TASKS = {"crossing": ("tasks.crossing", "CrossingTask"), "avoiding": ("tasks.avoiding_task", "AvoidingTask"),
         "pusht": ("tasks.pusht_task", "PushTTask")}


def get_task(name: str):
    if name not in TASKS:
        raise ConfigError(f"unknown task '{name}' (choose from {', '.join(TASKS)})")
    module, cls = TASKS[name]
    return getattr(importlib.import_module(module), cls)()
