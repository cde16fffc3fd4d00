"""slfm-example-forks: a complete slfm task plugin (see README.md).

Importing the package registers the gymnasium env `slfm_forks:Forks-v0` (gymnasium imports this package for
an id of that form)."""

import gymnasium as gym

from .demos import FORKS, dataset_folder, write_dataset
from .env import MAX_STEPS, ForksEnv
from .task import ForksTask, fork_label

if "Forks-v0" not in gym.registry:
    gym.register(id="Forks-v0", entry_point="slfm_forks.env:ForksEnv", max_episode_steps=MAX_STEPS)

__all__ = ["FORKS", "ForksEnv", "ForksTask", "dataset_folder", "fork_label", "write_dataset"]
