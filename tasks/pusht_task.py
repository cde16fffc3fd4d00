"""The PushT task as the training harness sees it: demonstrations -> training pairs."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset, Episode, episodes_to_dataset

BACKEND = "gym-pusht"


class PushTTask:
    name = "pusht"
    obs_dim = 20  # 9 block keypoints, agent x, y
    act_dim = 2  # absolute agent target

    def defaults(self) -> dict[str, Any]:
        # Diffusion Policy's low-dim PushT setting: 2 observation frames, a 16-step action chunk
        # of which 8 are executed open-loop before the next policy call
        return {"data": {"obs_history": 2, "action_chunk": 16, "execute_steps": 8, "resimulate": False,
                         "n_demos": 16},
                "env": {"backend": BACKEND}}

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        if cfg.env.backend not in (BACKEND, "auto"):
            raise ConfigError(f"PushT runs on the {BACKEND} simulator only (env.backend = '{cfg.env.backend}')")
        if cfg.data.source not in ("real", "scripted"):
            raise ConfigError(f"unknown pusht data source '{cfg.data.source}' (real | scripted)")
        return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, backend=BACKEND))

    def demos(self, cfg: RunConfig, data_root: Path | None):
        from tasks.pusht_data import load_pusht_demos, pusht_store, scripted_pusht_demos

        if cfg.data.source == "scripted":
            return scripted_pusht_demos(cfg.data.n_demos, cfg.seed)
        return load_pusht_demos(pusht_store(data_root))

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        episodes = [Episode(obs=d.obs, actions=d.actions) for d in self.demos(cfg, data_root)]
        return episodes_to_dataset(episodes, cfg.data.obs_history, cfg.data.action_chunk, pad="edge")
