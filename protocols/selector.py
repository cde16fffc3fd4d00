"""Route control as a reinforcement-learning environment (closed-loop selectors of a frozen policy).

With the policy frozen, a selector chooses what the policy's latent does for the next `every`
policy calls, `slots` times from the start; after the last slot the policy samples freely to the
episode's end (with `zero_noise`, at fixed draws). The reward is 1 when the episode ends successfully
on the target route, else 0 (given at the end). What the selector sets is the run's `Steering`
(protocols/control.py): the handle (Discrete(K)), a noise codebook atom (Discrete(M)) or a continuous
initial source noise vector (Box(-NOISE_BOUND, NOISE_BOUND, (initial_noise_dim,)): DSRL's action, bounded as a source
draw almost always is; actions outside are clipped to it. The Box is the source's own scale rather
than [-1, 1], so a fresh Gaussian PPO actor, mean 0 and s.d. 1, samples the source distribution).

`SelectorBatch` holds N such episodes advancing together on the task's simulator (one batched
policy call per chunk boundary, as in deployment); `SelectorEnv` is the gymnasium.Env of one
episode on top of it, for any RL library. Observation: the policy's own state (its normalised
observation history, the numbers the policy network reads) followed by the target outcome one-hot
(over the task's outcome labels, 24 routes on Avoiding; over the targets where the task's set is
not finite) and the slot index one-hot (`slots`). With `zero_noise` the
calls a selector sets take fixed values for the draws it does not set (`slfm control
--source-noise zero`: the handle's mean, or the handle drawn at the uniform 0.5), and so do the calls
after the last slot (the handle drawn at the uniform 0.5, source noise 0). Streams stay
keyed by (seed, episode, call, purpose): an episode's free sampling, noise and outcome depend
only on its stream episode id and the selector's actions, so a selector evaluated twice on the
same episodes gets the same rollouts, and the stream episode ids of training and evaluation can
be kept apart exactly as `slfm control` keeps fit and test apart.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from slfm_cli.core import rng
from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import ConfigError

from .control import NOISE_BOUND, Steering, TaskEvaluation
from .rollout import Intervention, Rollouts


def handle_steering(ck: Checkpoint) -> Steering:
    """The handle interface of a checkpoint's policy (the selector's default)."""
    return Steering("handle", "", ck.policy.n_handles, int(ck.policy.initial_noise_dim), None)


class SelectorBatch:
    """N selector episodes on one batch environment; every row decides at the same slots."""

    def __init__(self, ck: Checkpoint, bench: TaskEvaluation, seed: int, every: int = 5, slots: int = 4,
                 targets: tuple[str, ...] | None = None, zero_noise: bool = False, steering: Steering | None = None):
        steering = handle_steering(ck) if steering is None else steering
        if steering.interface != "noise" and not ck.policy.has_handles:
            raise ConfigError(f"method '{ck.cfg.method}' has no handles to select")
        if steering.interface == "both":
            raise ConfigError("a closed-loop selector sets the handle or the noise; --interface both has open-loop "
                              "searches only (exhaustive, cem)")
        if every < 1 or slots < 1:
            raise ConfigError("every and slots must be >= 1")
        self.ck, self.bench, self.seed, self.every, self.slots = ck, bench, seed, every, slots
        self.zero_noise, self.steering = zero_noise, steering
        self.targets = bench.labels if targets is None else tuple(targets)
        self.labels = self.targets if bench.task.outcome_labels is None else bench.labels  # the target one-hot's
        self.n_handles = ck.policy.n_handles
        self.obs_size = ck.obs_norm.mean.shape[0]  # obs_history x obs_dim, as the policy reads it
        self.size = self.obs_size + len(self.labels) + slots

    def action_space(self):
        """Discrete(K) handles, Discrete(M) codebook atoms, or the bounded Box of continuous noise."""
        st = self.steering
        if st.categorical:
            return gym.spaces.Discrete(st.n_options)
        return gym.spaces.Box(-NOISE_BOUND, NOISE_BOUND, (st.noise_dim,), np.float32)

    def observe(self, state, target_index: np.ndarray, slot: np.ndarray) -> np.ndarray:
        obs = self.ck.obs_norm.encode(state.history.reshape(len(state.history), -1))
        route = np.zeros((len(obs), len(self.labels)))
        route[np.arange(len(obs)), [self.labels.index(self.targets[i]) for i in target_index]] = 1.0
        slots = np.zeros((len(obs), self.slots))
        slots[np.arange(len(obs)), np.minimum(slot, self.slots - 1)] = 1.0
        return np.concatenate([obs, route, slots], axis=1).astype(np.float32)

    def target_of(self, episodes: np.ndarray) -> np.ndarray:
        """The target drawn for each stream episode (a named stream, independent of the policy's)."""
        u = rng.uniform(self.seed, np.asarray(episodes), 0, "selector/target", 1)[:, 0]
        return np.minimum((u * len(self.targets)).astype(np.int64), len(self.targets) - 1)

    def reset(self, episodes: np.ndarray, targets: np.ndarray | None = None):
        """Fresh episodes at the start, paused before their first policy call; returns (runner, state,
        target indices)."""
        episodes = np.asarray(episodes, dtype=np.int64)
        runner = Rollouts(self.ck, self.seed, self.bench.evaluation.make())
        state = runner.initial(episodes)
        return runner, state, self.target_of(episodes) if targets is None else np.asarray(targets)

    def advance(self, runner: Rollouts, state, actions: np.ndarray, slot: np.ndarray):
        """Apply the selector's `actions` (handles, atom indices or noise vectors, one per row) to the next
        `every` calls of every live row; rows past their last slot run freely to the end. Returns the new state."""
        start = state.calls.copy()
        last = slot >= self.slots - 1
        n, st = len(start), self.steering
        branch = np.zeros(n, dtype=np.int64)
        if st.interface == "handle":
            iv = Intervention(first_call=start, window=self.every, handle=np.asarray(actions, dtype=np.int64),
                              noise_branch=branch, zero_noise=self.zero_noise, fixed_after=self.zero_noise)
        else:
            noise = (st.atoms[np.asarray(actions, dtype=np.int64)] if st.categorical
                     else np.clip(np.asarray(actions, dtype=np.float64).reshape(n, -1), -NOISE_BOUND, NOISE_BOUND))
            iv = Intervention(first_call=start, window=self.every, handle=np.full(n, -1, dtype=np.int64),
                              noise_branch=branch, noise=noise, fixed_handle_draw=self.zero_noise,
                              fixed_after=self.zero_noise)
        stop = np.where(last, np.iinfo(np.int64).max, start + self.every)
        return runner.run(state, intervention=iv, stop_at_call=stop)

    def outcome(self, state, target_index: np.ndarray) -> tuple[np.ndarray, list[str]]:
        routes = self.bench.outcomes(state.env)
        hit = np.array([r == self.targets[t] for r, t in zip(routes, target_index, strict=True)])
        return (hit & self.bench.success(state.env)).astype(np.float64), routes


class SelectorEnv(gym.Env):
    """gymnasium.Env of one selector episode. Stream episode ids run through [episodes[0],
    episodes[1]) and wrap around (reset(seed=s) restarts them at episodes[0] + s), or are given
    by reset(options={"episode": e, "target": "012"}); the target is the one drawn for the
    episode unless given."""

    metadata = {"render_modes": []}

    def __init__(self, ck: Checkpoint, bench: TaskEvaluation, seed: int = 0, every: int = 5, slots: int = 4,
                 targets: tuple[str, ...] | None = None, episodes: tuple[int, int] = (0, 1_000_000),
                 zero_noise: bool = False, steering: Steering | None = None):
        super().__init__()
        if not 0 <= episodes[0] < episodes[1]:
            raise ConfigError(f"episodes must be a range [A, B) with 0 <= A < B, got {episodes}")
        self.batch = SelectorBatch(ck, bench, seed, every, slots, targets, zero_noise, steering)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.batch.size,), np.float32)
        self.action_space = self.batch.action_space()
        self.episodes = episodes
        self._next = episodes[0]
        self._runner = self._state = None

    def reset(self, *, seed=None, options=None):
        # an episode's streams come from its stream episode id: reset(seed=s) restarts the ids at
        # episodes[0] + s (mod the range), so a seeded reset replays the same episode
        super().reset(seed=seed)
        if seed is not None:
            self._next = self.episodes[0] + int(seed) % (self.episodes[1] - self.episodes[0])
        options = options or {}
        episode = int(options.get("episode", self._next))
        self._next = episode + 1 if episode + 1 < self.episodes[1] else self.episodes[0]
        target = options.get("target")
        targets = None if target is None else np.array([self.batch.targets.index(target)])
        self._runner, self._state, self._target = self.batch.reset(np.array([episode]), targets)
        self._slot = np.zeros(1, dtype=np.int64)
        info = {"episode": episode, "target": self.batch.targets[int(self._target[0])]}
        return self.batch.observe(self._state, self._target, self._slot)[0], info

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() first")
        if not self.action_space.contains(np.asarray(action, dtype=self.action_space.dtype)):
            raise ValueError(f"action must lie in {self.action_space}")
        self._state = self.batch.advance(self._runner, self._state, np.asarray(action)[None], self._slot)
        self._slot += 1
        done = bool(self._state.env.done[0])
        reward = 0.0
        info: dict = {}
        if done:
            reward_arr, routes = self.batch.outcome(self._state, self._target)
            reward = float(reward_arr[0])
            info = {"route": routes[0], "success": bool(self.batch.bench.success(self._state.env)[0])}
        return self.batch.observe(self._state, self._target, self._slot)[0], reward, done, False, info
