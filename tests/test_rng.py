"""Counter-based streams: pure functions of (seed, episode, call, purpose)."""

import numpy as np
import pytest
import torch

from slfm_cli.core import rng

MASK = (1 << 64) - 1


def test_same_key_same_numbers():
    a = rng.uniform(7, np.arange(4), 3, "handle", 5)
    b = rng.uniform(7, np.arange(4), 3, "handle", 5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(rng.normal(7, [1, 2], 0, "x", 3), rng.Stream(7).normal([1, 2], 0, "x", 3))
    np.testing.assert_array_equal(rng.uniform(7, [1, 2], 0, "x", 3), rng.Stream(7).uniform([1, 2], 0, "x", 3))


@pytest.mark.parametrize("draw", [rng.uniform, rng.normal])
def test_batch_composition_does_not_matter(draw):
    alone = draw(11, 5, 2, "source_noise", 6)
    inside = draw(11, np.arange(10), 2, "source_noise", 6)
    assert alone.shape == (1, 6) and inside.shape == (10, 6)
    np.testing.assert_array_equal(alone[0], inside[5])
    # reversed / shuffled batches give the same rows
    perm = np.array([9, 3, 5, 0])
    np.testing.assert_array_equal(draw(11, perm, 2, "source_noise", 6), inside[perm])


def test_per_episode_calls_broadcast():
    calls = np.array([0, 1, 2])
    mixed = rng.uniform(3, np.arange(3), calls, "p", 2)
    for i in range(3):
        np.testing.assert_array_equal(mixed[i], rng.uniform(3, i, i, "p", 2)[0])


def test_different_keys_differ():
    base = rng.uniform(1, np.arange(8), 0, "handle", 4)
    for other in (rng.uniform(1, np.arange(8), 0, "source_noise", 4),  # purpose
                  rng.uniform(1, np.arange(8), 1, "handle", 4),  # policy call
                  rng.uniform(2, np.arange(8), 0, "handle", 4),  # seed
                  rng.uniform(1, np.arange(8) + 8, 0, "handle", 4)):  # episode
        assert not np.any(base == other)
    # rows and columns within one draw differ too
    assert len(np.unique(base)) == base.size
    assert rng.purpose_id("handle") != rng.purpose_id("source_noise")
    assert rng.purpose_id("handle") == rng.purpose_id("handle")


def test_uniform_open_interval_and_moments():
    u = rng.uniform(0, np.arange(1000), 0, "u", 100)
    assert u.dtype == np.float64 and u.shape == (1000, 100)
    assert u.min() > 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.01
    assert abs(u.var() - 1 / 12) < 0.003
    hist = np.histogram(u, bins=10, range=(0, 1))[0] / u.size
    np.testing.assert_allclose(hist, 0.1, atol=0.01)


def test_normal_moments():
    z = rng.normal(0, np.arange(1000), 0, "z", 100)
    assert z.shape == (1000, 100) and np.isfinite(z).all()
    assert abs(z.mean()) < 0.02
    assert abs(z.std() - 1.0) < 0.02
    assert abs((z**4).mean() - 3.0) < 0.15  # Gaussian kurtosis
    assert abs((np.abs(z) < 1).mean() - 0.6827) < 0.01
    # the cos and sin halves are uncorrelated
    assert abs(np.corrcoef(z[:, :50].ravel(), z[:, 50:].ravel())[0, 1]) < 0.02


@pytest.mark.parametrize("n", [1, 3, 7])
def test_normal_odd_n(n):
    z = rng.normal(4, np.arange(3), 0, "z", n)
    assert z.shape == (3, n) and np.isfinite(z).all()
    # the first n of an odd draw are the first n of the next even draw (same uniforms)
    np.testing.assert_array_equal(z, rng.normal(4, np.arange(3), 0, "z", n + 1)[:, :n])


def _np_state_equal(a, b):
    return a[0] == b[0] and np.array_equal(a[1], b[1]) and a[2:] == b[2:]


def test_no_global_rng_touched():
    np_state, torch_state = np.random.get_state(), torch.random.get_rng_state()
    rng.uniform(0, np.arange(10), 0, "u", 3)
    rng.normal(0, np.arange(10), 0, "z", 3)
    assert _np_state_equal(np_state, np.random.get_state())
    assert torch.equal(torch_state, torch.random.get_rng_state())


# --- the top of the uniform range -------------------------------------------------------------
# SplitMix's finaliser is a bijection, so a key whose first hash word is all ones can be built by
# running the chain backwards. That word is the largest the stream can produce.

def _unxorshift(y: int, s: int) -> int:
    x = y
    for _ in range(64 // s + 1):
        x = y ^ (x >> s)
    return x & MASK


def _unmix(y: int) -> int:
    x = _unxorshift(y, 31)
    x = (x * pow(int(rng._M2), -1, 1 << 64)) & MASK
    x = _unxorshift(x, 27)
    x = (x * pow(int(rng._M1), -1, 1 << 64)) & MASK
    x = _unxorshift(x, 30)
    return (x - int(rng._GOLDEN)) & MASK


def _mix(x: int) -> int:
    return int(rng._mix(np.array([x], dtype=np.uint64))[0])


def _seed_for_first_word(word: int, episode: int = 0, call: int = 0, purpose: str = "p") -> int:
    h = _unmix(word) ^ _mix(0)
    h = _unmix(h) ^ rng.purpose_id(purpose)
    h = _unmix(h) ^ call
    h = _unmix(h) ^ episode
    return _unmix(h)


def test_key_inversion_reaches_the_largest_word():
    for word in (MASK, 12345, 1 << 63):
        seed = _seed_for_first_word(word)
        assert int(rng._words(seed, 0, 0, "p", 1)[0, 0]) == word
    # the smallest word maps strictly above zero
    assert rng.uniform(_seed_for_first_word(0), 0, 0, "p", 1)[0, 0] > 0.0


def test_uniform_never_reaches_one():
    u = rng.uniform(_seed_for_first_word(MASK), 0, 0, "p", 1)[0, 0]
    assert u < 1.0
