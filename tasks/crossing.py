"""Crossing-flow diagnostic: a 2-D action problem whose handle paths cross.

Two handles with fixed sources at (-1,-1) and (-1,+1); two target modes at (+1,+1)
and (+1,-1). Handle 0 is coupled to (+1,+1) and handle 1 to (+1,-1), so the straight
conditional paths cross at the origin at t = 1/2. The "state" variant adds a scalar
state s in {-1, +1}: s = +1 keeps the crossed coupling, s = -1 pairs each handle with
the mode on its own side (parallel paths), so the state decides which pairs cross.

Why a fixed source and a fixed coupling: with the learned mixture the NLL would pull
each source component onto a target mode and nothing would cross. Fixing the sources
and training with the coupling above (the dataset's `labels`; floor alpha = 0, since
both handles are live by construction and any floor would teach each handle a share
of the other's mode) isolates the question the diagnostic asks: can one shared field
that never sees z carry each handle to its own mode through the crossing?
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from slfm_cli.core import rng
from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset

SOURCES = np.array([[-1.0, -1.0], [-1.0, 1.0]])
TARGETS = np.array([[1.0, 1.0], [1.0, -1.0]])
SOURCE_SIGMA = 0.2
TARGET_SIGMA = 0.1
VARIANTS = ("default", "state")


def coupled_mode(handle: np.ndarray, state: np.ndarray) -> np.ndarray:
    """Target mode of each handle: crossed (mode = handle) when s >= 0, parallel otherwise."""
    handle = np.asarray(handle)
    return np.where(np.asarray(state) >= 0, handle, 1 - handle)


def nearest(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    return np.argmin(((points[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)


def sample_targets(seed: int, n: int, state: np.ndarray, purpose: str) -> tuple[np.ndarray, np.ndarray]:
    """n target actions and their modes; modes equally likely."""
    ids = np.arange(n)
    mode = (rng.uniform(seed, ids, 0, f"{purpose}/mode", 1)[:, 0] < 0.5).astype(np.int64)
    noise = rng.normal(seed, ids, 0, f"{purpose}/noise", 2)
    del state  # the target marginal is the same for every state
    return TARGETS[mode] + TARGET_SIGMA * noise, mode


def states(seed: int, n: int, variant: str) -> np.ndarray:
    if variant == "default":
        return np.zeros(n)
    u = rng.uniform(seed, np.arange(n), 0, "crossing/state", 1)[:, 0]
    return np.where(u < 0.5, -1.0, 1.0)


def energy_distance(x: np.ndarray, y: np.ndarray) -> float:
    """2 E|X-Y| - E|X-X'| - E|Y-Y'| (V-statistic)."""
    def mean_dist(p, q):
        return float(np.sqrt(((p[:, None, :] - q[None]) ** 2).sum(-1)).mean())
    return 2 * mean_dist(x, y) - mean_dist(x, x) - mean_dist(y, y)


class CrossingTask:
    name = "crossing"
    obs_dim = 1
    act_dim = 2

    def defaults(self) -> dict[str, Any]:
        return {
            "model": {"n_handles": 2, "width": 128, "depth": 3, "head_depth": 1, "source": "fixed",
                      "fixed_means": SOURCES.tolist(), "fixed_sigma": SOURCE_SIGMA},
            "loss": {"coupling": "labels", "alpha": 0.0},
            "data": {"normalize_obs": False, "normalize_actions": False, "n_samples": 4096},
            "env": {"backend": "none"},
            "train": {"epochs": 300, "batch_size": 512, "checkpoint_every": 100},
        }

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        return cfg

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        if cfg.data.variant not in VARIANTS:
            raise ConfigError(f"unknown crossing variant '{cfg.data.variant}' (choose from {VARIANTS})")
        n = cfg.data.n_samples
        s = states(cfg.seed, n, cfg.data.variant)
        a, mode = sample_targets(cfg.seed, n, s, "crossing/train")
        # the handle whose coupled mode is `mode`: the coupling is its own inverse
        labels = coupled_mode(mode, s)
        return Dataset(obs=s[:, None], actions=a, labels=labels.astype(np.int64))
