"""The Avoiding task as the training harness sees it: demonstrations -> training pairs."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset, Episode, episodes_to_dataset


class AvoidingTask:
    name = "avoiding"
    obs_dim = 4  # [des_x, des_y, c_x, c_y]
    act_dim = 2  # change of the commanded position

    def defaults(self) -> dict[str, Any]:
        # A 3-frame history consistent with the simulator (re-simulated actual positions)
        # is what gave route diversity in early runs; 4-step chunks executed open-loop.
        return {"data": {"obs_history": 3, "action_chunk": 4, "execute_steps": 4, "resimulate": True}}

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        """The config with env.backend resolved ("auto" -> d3il when D3IL's model files are found)."""
        from tasks.data_root import d3il_models_dir

        backend = cfg.env.backend
        if backend == "auto":
            # the scripted demonstrator is generated on the point mass, so it trains for it
            found = d3il_models_dir(data_root).is_dir() and cfg.data.source != "scripted"
            backend = "d3il" if found else "pointmass"
        if backend == "none":
            raise ConfigError("env.backend 'none' has no Avoiding simulator (choose d3il | pointmass)")
        if backend == "d3il" and cfg.data.source == "scripted":
            raise ConfigError("data.source=scripted is generated on the point mass: use env.backend=pointmass")
        data = cfg.data
        if backend == "d3il":
            # the recordings are the Panda's own positions: nothing to re-simulate
            data = dataclasses.replace(data, resimulate=False)
        return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, backend=backend), data=data)

    def demos(self, cfg: RunConfig, data_root: Path | None):
        from tasks.avoiding_data import load_avoiding_demos, scripted_demos
        from tasks.data_root import avoiding_data_dir

        if cfg.data.source == "scripted":
            return scripted_demos(cfg.data.n_demos, cfg.seed)
        if cfg.data.source != "real":
            raise ConfigError(f"unknown avoiding data source '{cfg.data.source}' (real | scripted)")
        return load_avoiding_demos(avoiding_data_dir(data_root), resimulate=cfg.data.resimulate)

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        episodes = [Episode(obs=d.obs, actions=d.actions) for d in self.demos(cfg, data_root)]
        return episodes_to_dataset(episodes, cfg.data.obs_history, cfg.data.action_chunk)
