"""Global action clusters for the global-source baselines (MM-FM, modal coupling).

Seeded k-means++ / Lloyd and an isotropic Gaussian mixture by EM; all randomness from
`slfm_cli.core.rng` streams.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from . import rng


def _kmeans_pp(x: np.ndarray, k: int, seed: int) -> np.ndarray:
    u = rng.uniform(seed, np.arange(k), 0, "cluster/kmeans++", 1)[:, 0]
    centres = [x[min(int(u[0] * len(x)), len(x) - 1)]]
    for j in range(1, k):
        d2 = np.min(((x[:, None, :] - np.asarray(centres)[None]) ** 2).sum(-1), axis=1)
        cdf = np.cumsum(d2) / d2.sum()
        centres.append(x[min(int(np.searchsorted(cdf, u[j])), len(x) - 1)])
    return np.asarray(centres)


def kmeans(x: np.ndarray, k: int, seed: int, iters: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """(centres (k, d), labels (n,)) by Lloyd's algorithm from a k-means++ start."""
    centres = _kmeans_pp(x, k, seed)
    labels = np.zeros(len(x), dtype=np.int64)
    for _ in range(iters):
        labels = ((x[:, None, :] - centres[None]) ** 2).sum(-1).argmin(1)
        new = np.array([x[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(k)])
        if np.allclose(new, centres):
            break
        centres = new
    return centres, labels


@dataclass(frozen=True)
class IsotropicGMM:
    weights: np.ndarray  # (k,)
    means: np.ndarray  # (k, d)
    sigma: np.ndarray  # (k,)


def fit_isotropic_gmm(x: np.ndarray, k: int, seed: int, iters: int = 200) -> IsotropicGMM:
    """EM for sum_k w_k N(mu_k, sigma_k^2 I), started from k-means."""
    n, d = x.shape
    means, labels = kmeans(x, k, seed)
    resp = np.eye(k)[labels]
    for _ in range(iters):
        nk = resp.sum(0) + 1e-9
        weights = nk / n
        means = (resp.T @ x) / nk[:, None]
        sq = ((x[:, None, :] - means[None]) ** 2).sum(-1)
        sigma = np.sqrt((resp * sq).sum(0) / (nk * d)).clip(1e-3)
        log_p = np.log(weights) - 0.5 * sq / sigma**2 - d * np.log(sigma)
        log_p -= log_p.max(1, keepdims=True)
        new = np.exp(log_p)
        new /= new.sum(1, keepdims=True)
        if np.abs(new - resp).max() < 1e-6:
            resp = new
            break
        resp = new
    return IsotropicGMM(weights=weights, means=means, sigma=sigma)


def fixed_anchors(k: int, d: int, radius: float, seed: int) -> np.ndarray:
    """k orthogonal directions of length `radius` (k <= d; otherwise unit-norm random directions)."""
    g = rng.normal(seed, np.arange(max(k, d)), 0, "cluster/anchors", d)
    if k <= d:
        q, _ = np.linalg.qr(g[:d].T)
        return radius * q.T[:k]
    return radius * g[:k] / np.linalg.norm(g[:k], axis=1, keepdims=True)


def best_pairing(centres: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """pairing[j] = anchor of cluster j, minimising total squared distance (exhaustive, k <= 8)."""
    k = len(centres)
    cost = ((centres[:, None, :] - anchors[None]) ** 2).sum(-1)
    best = min(itertools.permutations(range(k)), key=lambda p: sum(cost[j, p[j]] for j in range(k)))
    return np.asarray(best, dtype=np.int64)
