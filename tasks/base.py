"""The task interface every benchmark implements, and the registry of tasks."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from slfm_cli.core.config import RunConfig
from slfm_cli.core.data import Dataset


class Task(Protocol):
    name: str
    obs_dim: int  # one observation frame
    act_dim: int  # one action

    def defaults(self) -> dict[str, Any]:
        """Config overrides (same nesting as RunConfig) that this task trains with by default."""

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        """cfg with whatever the task decides when a run starts (e.g. the simulator backend)."""

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        """Training pairs built with cfg.data's history and chunking (un-normalised)."""
