"""Demonstrations to training pairs: observation history, action chunks, z-score normaliser."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


class DataError(ValueError):
    """Malformed or missing demonstration data."""


@dataclass(frozen=True)
class Episode:
    obs: np.ndarray  # (T, obs_dim)
    actions: np.ndarray  # (T, act_dim)


@dataclass(frozen=True)
class Dataset:
    obs: np.ndarray  # (N, obs_history * obs_dim), oldest frame first
    actions: np.ndarray  # (N, action_chunk * act_dim), first action first
    labels: np.ndarray | None = None  # (N,) handle labels for the 'labels' coupling

    def __len__(self) -> int:
        return self.obs.shape[0]


def history_window(frames: np.ndarray, t: int, n: int) -> np.ndarray:
    """Frames t-n+1..t, the first frame repeated before the episode starts."""
    idx = np.clip(np.arange(t - n + 1, t + 1), 0, None)
    return frames[idx].reshape(-1)


def episodes_to_dataset(episodes: list[Episode], obs_history: int, action_chunk: int, pad: str = "zero") -> Dataset:
    """One pair per step; a chunk running past the end is padded with zero actions (`zero`: the
    hold of a relative action) or with the episode's last action (`edge`: absolute targets)."""
    obs, acts = [], []
    for ep in episodes:
        T = ep.obs.shape[0]
        tail = np.zeros((action_chunk, ep.actions.shape[1])) if pad == "zero" else np.repeat(
            ep.actions[-1:], action_chunk, axis=0)
        padded = np.concatenate([ep.actions, tail])
        for t in range(T):
            obs.append(history_window(ep.obs, t, obs_history))
            acts.append(padded[t : t + action_chunk].reshape(-1))
    if not obs:
        raise DataError("no demonstration steps to train on")
    return Dataset(obs=np.asarray(obs, dtype=np.float64), actions=np.asarray(acts, dtype=np.float64))


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension z-score; dimensions with (near) zero spread keep unit scale."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, enabled: bool = True) -> Normalizer:
        """Fitted to the rows of x; non-finite data, or data so large that the mean or spread
        overflows (a normaliser that would turn every input into nan or 0), is a DataError."""
        x = np.asarray(x)
        if not np.isrealobj(x) or not np.issubdtype(x.dtype, np.number):
            raise DataError(f"cannot fit a normaliser to data of dtype {x.dtype} (real numbers expected)")
        if not np.isfinite(x).all():
            raise DataError("cannot fit a normaliser: the training data hold non-finite values")
        if not enabled:
            return cls(np.zeros(x.shape[1]), np.ones(x.shape[1]))
        with np.errstate(over="ignore", invalid="ignore"):
            mean, std = x.mean(0), x.std(0)
        if not (np.isfinite(mean).all() and np.isfinite(std).all()):
            raise DataError("cannot fit a normaliser: the training data's mean or spread overflows "
                            f"(largest magnitude {float(np.abs(x).max()):.3g})")
        return cls(mean, np.where(std < 1e-6, 1.0, std))

    def encode(self, x):
        if isinstance(x, torch.Tensor):
            return (x - torch.as_tensor(self.mean, dtype=x.dtype)) / torch.as_tensor(self.std, dtype=x.dtype)
        return (x - self.mean) / self.std

    def decode(self, x):
        if isinstance(x, torch.Tensor):
            return x * torch.as_tensor(self.std, dtype=x.dtype) + torch.as_tensor(self.mean, dtype=x.dtype)
        return x * self.std + self.mean
