"""Counter-based random streams keyed by (seed, episode, policy call, purpose).

Every draw in slfm is a pure function of its key: there is no generator state to
advance, so two branches that share a prefix draw identical numbers at the same
policy call no matter how many other episodes run beside them, and a resumed run
draws what the uninterrupted one would have. The hash is SplitMix64's finaliser
applied to the key words in turn; normals come from Box-Muller on pairs of uniforms.
"""

from __future__ import annotations

import zlib

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_TWO_POW_52 = float(2**52)


def purpose_id(purpose: str) -> int:
    """A stable integer for a purpose name ("source_noise", "handle", ...)."""
    return zlib.crc32(purpose.encode("utf-8"))


def _mix(x: np.ndarray) -> np.ndarray:
    x = x + _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def _words(seed: int, episode, call, purpose: str, n: int) -> np.ndarray:
    """uint64 hash words, shape (len(episode), n), one row per episode."""
    episode = np.atleast_1d(np.asarray(episode, dtype=np.int64)).astype(np.uint64)
    call = np.broadcast_to(np.asarray(call, dtype=np.int64).astype(np.uint64), episode.shape)
    with np.errstate(over="ignore"):
        h = _mix(np.full(episode.shape, np.uint64(seed & 0xFFFFFFFFFFFFFFFF), dtype=np.uint64))
        h = _mix(h ^ episode)
        h = _mix(h ^ call)
        h = _mix(h ^ np.uint64(purpose_id(purpose)))
        idx = np.arange(n, dtype=np.uint64)
        return _mix(h[:, None] ^ _mix(idx)[None, :])


def uniform(seed: int, episode, call, purpose: str, n: int) -> np.ndarray:
    """Uniforms in the open interval (0, 1), shape (len(episode), n), float64."""
    w = _words(seed, episode, call, purpose, n)
    # 52 bits keep (k + 0.5) / 2^52 exact in float64, so 0 and 1 are never returned
    return ((w >> np.uint64(12)).astype(np.float64) + 0.5) / _TWO_POW_52


def normal(seed: int, episode, call, purpose: str, n: int) -> np.ndarray:
    """Standard normals, shape (len(episode), n), float64 (Box-Muller)."""
    m = (n + 1) // 2
    u = uniform(seed, episode, call, purpose, 2 * m)
    r = np.sqrt(-2.0 * np.log(u[:, :m]))
    theta = 2.0 * np.pi * u[:, m:]
    z = np.concatenate([r * np.cos(theta), r * np.sin(theta)], axis=1)
    return z[:, :n]


class Stream:
    """A named stream bound to a seed: `Stream(seed).normal(episodes, call, "source_noise", d)`."""

    def __init__(self, seed: int):
        self.seed = int(seed)

    def uniform(self, episode, call, purpose: str, n: int) -> np.ndarray:
        return uniform(self.seed, episode, call, purpose, n)

    def normal(self, episode, call, purpose: str, n: int) -> np.ndarray:
        return normal(self.seed, episode, call, purpose, n)
