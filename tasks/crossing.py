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
import pandas as pd
import torch

from slfm_cli.core import rng
from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset
from slfm_cli.core.tables import FLOAT, INT, STR, TableSchema
from slfm_cli.core.task_contract import Task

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


class CrossingTask(Task):
    """A sampling task: the harness draws actions for states (no simulator); `sample` makes its tables."""

    name = "crossing"
    label = "crossing-flow diagnostic"
    obs_dim = 1
    act_dim = 2
    simulated = False
    sample_schemas = {
        "samples": TableSchema({"method": STR, "seed": INT, "kind": STR, "handle": INT, "a_x": FLOAT, "a_y": FLOAT},
                               ("method", "seed", "eval_seed", "state", "kind", "handle", "sample")),
        "paths": TableSchema({"method": STR, "seed": INT, "kind": STR, "handle": INT, "sample": INT, "step": INT,
                              "x": FLOAT, "y": FLOAT},
                             ("method", "seed", "eval_seed", "state", "kind", "handle", "sample", "step")),
    }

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

    def smallest_run(self, folder: Path) -> dict[str, Any]:
        """The built-in data's smallest run (no files)."""
        return {**super().smallest_run(folder), "data": {"n_samples": 64}}

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        if cfg.data.variant not in VARIANTS:
            raise ConfigError(f"unknown crossing variant '{cfg.data.variant}' (choose from {VARIANTS})")
        n = cfg.data.n_samples
        s = states(cfg.seed, n, cfg.data.variant)
        a, mode = sample_targets(cfg.seed, n, s, "crossing/train")
        # the handle whose coupled mode is `mode`: the coupling is its own inverse
        labels = coupled_mode(mode, s)
        return Dataset(obs=s[:, None], actions=a, labels=labels.astype(np.int64))

    def sample(self, ck, seed: int, n_samples: int, n_paths: int) -> dict[str, object]:
        """{'samples': per-sample table, 'paths': integration paths} of a deployment (`sample_crossing`)."""
        samples, paths = sample_crossing(ck, seed, n_samples, n_paths)
        return {"samples": samples, "paths": paths}


# --- sampling a trained policy on the diagnostic -------------------------------------------------

def _state_values(variant: str) -> list[float]:
    return [0.0] if variant == "default" else [-1.0, 1.0]


def intended_modes(ck: Checkpoint, handle: np.ndarray, state: float) -> np.ndarray:
    """The target mode each handle is trained toward under the method's own coupling.

    Fixed-source methods use the diagnostic's coupling; global-source methods (MM-FM, modal
    coupling) pair a handle with a global action cluster, whose centre lies at one mode.
    """
    policy = ck.policy
    if hasattr(policy, "cluster_centres"):
        centres = ck.act_norm.decode(policy.cluster_centres.double().numpy())
        cluster_of_handle = np.argsort(policy.cluster_to_handle.numpy())
        modes = nearest(centres[cluster_of_handle], TARGETS)
        return modes[handle]
    return coupled_mode(handle, np.full(len(handle), state))


def sample_crossing(ck: Checkpoint, seed: int, n: int, n_paths: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per-sample table and per-step path table.

    Forced handles share their source noise sample by sample (same stream key), so the
    handle is the only difference between the k-th forced sets.
    """
    policy, cfg = ck.policy, ck.cfg
    ids = np.arange(n)
    eps = torch.from_numpy(rng.normal(seed, ids, 0, "crossing/source_noise", policy.noise_dim)).float()
    u = torch.from_numpy(rng.uniform(seed, ids, 0, "crossing/handle", 1)[:, 0]).float()
    rows, paths = [], []
    for s in _state_values(cfg.data.variant):
        obs = ck.obs_norm.encode(torch.full((n, 1), s))
        runs = [("free", None)]
        if policy.has_handles:
            runs += [("forced", k) for k in range(policy.n_handles)]
        for kind, k in runs:
            forced = None if k is None else torch.full((n,), k, dtype=torch.long)
            out = policy.sample(obs.float(), u, eps, handle=forced, return_path=True)
            action = ck.act_norm.decode(out.action).numpy()
            x0 = ck.act_norm.decode(out.source[:, : policy.act_dim]).numpy()
            handle = out.handle.numpy() if policy.has_handles else np.full(n, -1)
            intended = intended_modes(ck, handle, s) if k is not None else np.full(n, -1)
            rows.append(pd.DataFrame({
                "state": s, "kind": kind, "sample": ids, "handle": handle, "intended_mode": intended,
                "x0_x": x0[:, 0], "x0_y": x0[:, 1], "a_x": action[:, 0], "a_y": action[:, 1]}))
            path = ck.act_norm.decode(out.path[:, :n_paths, : policy.act_dim]).numpy()  # (S+1, P, 2)
            steps, samples = np.meshgrid(np.arange(path.shape[0]), np.arange(path.shape[1]), indexing="ij")
            paths.append(pd.DataFrame({
                "state": s, "kind": kind, "sample": samples.ravel(), "handle": np.repeat(
                    handle[None, :n_paths], path.shape[0], 0).ravel(), "step": steps.ravel(),
                "x": path[..., 0].ravel(), "y": path[..., 1].ravel()}))
        for ref in ("target_a", "target_b"):
            a, mode = sample_targets(seed, n, np.full(n, s), f"crossing/{ref}/{s}")
            rows.append(pd.DataFrame({"state": s, "kind": ref, "sample": ids, "handle": -1, "intended_mode": -1,
                                      "x0_x": np.nan, "x0_y": np.nan, "a_x": a[:, 0], "a_y": a[:, 1]}))
    samples_df = pd.concat(rows, ignore_index=True)
    paths_df = pd.concat(paths, ignore_index=True)
    for df in (samples_df, paths_df):
        df.insert(0, "seed", cfg.seed)
        df.insert(0, "method", cfg.method)
    return samples_df, paths_df


def crossing_metrics(samples: pd.DataFrame) -> dict[str, float]:
    """Handle identity, composite-path rate and energy distances for one method/seed."""
    out: dict[str, float] = {}
    forced = samples[samples.kind == "forced"]
    if len(forced):
        end = nearest(forced[["a_x", "a_y"]].to_numpy(), TARGETS)
        out["identity"] = float(np.mean(end == forced.intended_mode.to_numpy()))
    else:
        out["identity"] = float("nan")
    free = samples[samples.kind == "free"]
    start = nearest(free[["x0_x", "x0_y"]].to_numpy(), SOURCES)
    end = nearest(free[["a_x", "a_y"]].to_numpy(), TARGETS)
    out["composite"] = float(np.mean(end != coupled_mode(start, free.state.to_numpy())))
    fid, ref = [], []
    for s in sorted(samples.state.unique()):
        at = samples[samples.state == s]
        gen = at[at.kind == "free"][["a_x", "a_y"]].to_numpy()
        ta = at[at.kind == "target_a"][["a_x", "a_y"]].to_numpy()
        tb = at[at.kind == "target_b"][["a_x", "a_y"]].to_numpy()
        fid.append(energy_distance(gen, ta))
        ref.append(energy_distance(tb, ta))
    out["energy"] = float(np.mean(fid))
    out["energy_ref"] = float(np.mean(ref))
    return out
