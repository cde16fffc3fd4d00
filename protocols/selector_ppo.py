"""A closed-loop selector trained with PPO (stable-baselines3, optional extra `slfm[rl]`): of the handle
(the paper's selector), or of the initial source noise (DSRL's latent-noise policy: a Box action, or
a Discrete choice of codebook atoms).

1. Elites: the open-loop schedule `slfm control` chooses per target (exhaustive or CEM search on
   the fit episodes' streams).
2. Warm start: the PPO policy's actor is fitted to the elites' actions at every decision of every
   (target, fit episode) (behaviour cloning: cross-entropy for handles and atoms, the Gaussian's
   log-likelihood for noise vectors) until it reproduces them all (noise: every coordinate of its
   mean within BC_TOLERANCE), as the paper initialises its PPO selector from the CEM elites; the
   warm-started actor is scored on the test episodes before PPO (`warm_start_test_success`).
3. PPO on `SelectorVecEnv`: N selector episodes advancing together on one batch environment; a
   finished row restarts at once with the next stream episode id of the training range, its
   target drawn from the named target stream. With `bc_coef > 0` every PPO gradient step also
   descends `bc_coef` times the elites' negative log-likelihood on a minibatch of the warm start's
   decisions (a behaviour-cloning term that holds the actor near the elites while PPO searches).
4. Evaluation: the deterministic selector (most probable handle or atom, or the Gaussian's mean) on
   the held-out test episodes and on the fit episodes (its in-sample score), every target on every
   episode, beside the elites' open-loop schedules on the same streams.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import ConfigError

from .control import NO_PATH, ControlConfig, TaskEvaluation, control, row_plans, steering_for
from .rollout import RolloutState
from .selector import SelectorBatch

BC_TOLERANCE = 0.05  # a noise actor reproduces an elite decision when its mean is this close in every coordinate


def _sb3():
    try:
        import stable_baselines3
        from stable_baselines3.common.vec_env import VecEnv
    except ImportError:
        raise ConfigError("--search ppo needs stable-baselines3: pip install 'slfm[rl]'") from None
    return stable_baselines3, VecEnv


@dataclass(frozen=True)
class PPOConfig:
    timesteps: int = 20_000  # selector decisions
    n_envs: int = 32
    n_steps: int = 16  # decisions per env per PPO rollout
    batch_size: int = 128
    n_epochs: int = 4
    learning_rate: float = 3e-4
    ent_coef: float = 0.01
    # at most; the warm start stops once the actor reproduces every elite decision (accuracy 1): 200 fixed
    # epochs left 30% of the decisions of 24 x 1-call schedules wrong, and one wrong handle loses the route
    bc_epochs: int = 3000
    train_episodes: tuple[int, int] = (100_000, 1_000_000)  # stream ids PPO trains on (apart from fit/test)
    bc_coef: float = 0.0  # weight of the elites' behaviour-cloning term in every PPO gradient step (0: plain PPO)

    def _changes(self) -> list[tuple[str, float]]:
        """The settings that make this PPO another search than the default one (its own table and report row)."""
        return ([] if self.learning_rate == PPOConfig.learning_rate else [("lr", self.learning_rate)]) + (
            [("BC", self.bc_coef)] if self.bc_coef else [])

    @property
    def variant(self) -> str:
        """The search label's suffix (", lr 3e-05, BC 1")."""
        return "".join(f", {name} {value:g}" for name, value in self._changes())

    @property
    def tag(self) -> str:
        """The table name's suffix ("-lr3e-05-bc1")."""
        return "".join(f"-{name.lower()}{value:g}" for name, value in self._changes())

    def to_dict(self) -> dict:
        return asdict(self)


def make_vec_env(batch: SelectorBatch, n_envs: int, episodes: tuple[int, int]):
    _, VecEnv = _sb3()
    import gymnasium as gym

    class SelectorVecEnv(VecEnv):
        """n_envs selector episodes as one SB3 VecEnv; done rows restart with the next episode id."""

        def __init__(self):
            self.render_mode = None
            space = gym.spaces.Box(-np.inf, np.inf, (batch.size,), np.float32)
            super().__init__(n_envs, space, batch.action_space())
            self._next = episodes[0]
            self._actions = None

        def _ids(self, n: int) -> np.ndarray:
            ids = (self._next + np.arange(n) - episodes[0]) % (episodes[1] - episodes[0]) + episodes[0]
            self._next = int(ids[-1]) + 1 if n else self._next
            return ids

        def reset(self):
            self.runner, self.state, self.target = batch.reset(self._ids(n_envs))
            self.slot = np.zeros(n_envs, dtype=np.int64)
            return batch.observe(self.state, self.target, self.slot)

        def step_async(self, actions):
            self._actions = np.asarray(actions).reshape(n_envs, *self.action_space.shape)

        def step_wait(self):
            self.state = batch.advance(self.runner, self.state, self._actions, self.slot)
            self.slot += 1
            done = self.state.env.done.copy()
            reward, routes = batch.outcome(self.state, self.target)
            reward = np.where(done, reward, 0.0).astype(np.float32)
            obs = batch.observe(self.state, self.target, self.slot)
            infos = [{} for _ in range(n_envs)]
            rows = np.flatnonzero(done)
            if len(rows):
                for i in rows:
                    infos[i] = {"terminal_observation": obs[i], "route": routes[i],
                                "TimeLimit.truncated": False}
                _, fresh, fresh_target = batch.reset(self._ids(len(rows)))
                keep = np.flatnonzero(~done)
                merged = RolloutState.concatenate([self.state.take(keep), fresh])
                order = np.argsort(np.concatenate([keep, rows]), kind="stable")
                self.state = merged.take(order)
                self.target = np.concatenate([self.target[keep], fresh_target])[order]
                self.slot = np.concatenate([self.slot[keep], np.zeros(len(rows), dtype=np.int64)])[order]
                obs = batch.observe(self.state, self.target, self.slot)
            return obs, reward, done, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name)] * len(self._indices(indices))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise NotImplementedError("SelectorVecEnv has no per-env methods")

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._indices(indices))

        def _indices(self, indices):
            return range(n_envs) if indices is None else ([indices] if isinstance(indices, int) else indices)

    return SelectorVecEnv()


def play(batch: SelectorBatch, choose, episodes: np.ndarray, targets: np.ndarray):
    """Run `choose(obs, slot) -> actions` on every (episode, target) row; returns per-row reward,
    route and the (obs, action) pairs of every decision."""
    runner, state, target = batch.reset(episodes, targets)
    slot = np.zeros(len(episodes), dtype=np.int64)
    pairs_obs, pairs_act = [], []
    while True:
        live = ~state.env.done
        if not live.any() or (slot >= batch.slots).all():
            break
        obs = batch.observe(state, target, slot)
        actions = np.asarray(choose(obs, slot))
        pairs_obs.append(obs[live])
        pairs_act.append(actions[live])
        state = batch.advance(runner, state, actions, slot)
        slot += 1
    reward, routes = batch.outcome(state, target)
    return reward, routes, np.concatenate(pairs_obs), np.concatenate(pairs_act)


def _actor_actions(model, x, discrete: bool):
    """The deterministic selector's actions: the most probable option, or the Gaussian's mean."""
    dist = model.policy.get_distribution(x).distribution
    return dist.probs.argmax(-1) if discrete else dist.mean


def _elite_tensors(obs: np.ndarray, actions: np.ndarray):
    """(observations, actions, whether the actions are discrete) as the actor's tensors."""
    import torch

    discrete = np.issubdtype(actions.dtype, np.integer)
    return (torch.as_tensor(obs, dtype=torch.float32),
            torch.as_tensor(actions, dtype=torch.long if discrete else torch.float32), discrete)


def _elite_nll(policy, x, y):
    """The actor's mean negative log-likelihood of the elites' actions y at observations x."""
    return -policy.get_distribution(x).log_prob(y).mean()


def _behaviour_clone(model, obs: np.ndarray, actions: np.ndarray, epochs: int, seed: int) -> tuple[float, int]:
    """Fit the actor to the elites' actions until it reproduces all of them or `epochs` pass; returns the final
    training accuracy (the share of decisions reproduced) and the epochs run."""
    import torch

    policy = model.policy
    x, y, discrete = _elite_tensors(obs, actions)
    optimiser = torch.optim.Adam(policy.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(seed)

    def accuracy() -> float:
        with torch.no_grad():
            got = _actor_actions(model, x, discrete)
            same = got == y if discrete else ((got - y).abs() <= BC_TOLERANCE).all(-1)
            return float(same.float().mean())

    for epoch in range(1, epochs + 1):
        for idx in torch.randperm(len(x), generator=generator).split(256):
            loss = _elite_nll(policy, x[idx], y[idx])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        if epoch % 25 == 0 and accuracy() == 1.0:
            break
    return accuracy(), epoch


def _add_bc_term(model, obs: np.ndarray, actions: np.ndarray, coef: float, seed: int) -> None:
    """Make every PPO gradient step descend `coef` x the elites' negative log-likelihood as well.

    stable-baselines3's PPO.train has no place for another loss term; a step pre-hook on the policy's
    optimiser adds the term's gradient to the PPO gradient just before each step (after PPO's own
    gradient-norm clip, which the BC part does not go through). Minibatch k draws `batch_size` of the
    elites' decisions from the named stream (seed, k, "ppo_bc_batch")."""
    import torch

    from slfm_cli.core.rng import uniform

    policy = model.policy
    x, y, _ = _elite_tensors(obs, actions)
    step = [0]

    def add_gradient(optimiser, args, kwargs):
        pick = (uniform(seed, step[0], 0, "ppo_bc_batch", model.batch_size)[0] * len(x)).astype(np.int64)
        step[0] += 1
        with torch.enable_grad():
            loss = coef * _elite_nll(policy, x[pick], y[pick])
            loss.backward()

    policy.optimizer.register_step_pre_hook(add_gradient)


def train_selector(ck: Checkpoint, cfg: ControlConfig, ppo: PPOConfig, bench: TaskEvaluation,
                   warm_start: str = "exhaustive"):
    """(per-target table, the trained SB3 model, timing); see the module docstring."""
    import time

    import torch

    sb3, _ = _sb3()
    t0 = time.perf_counter()
    steering = steering_for(ck, cfg)
    # PPO trains on targets drawn from every outcome label (where the task's set is finite), whatever it is scored on
    batch = SelectorBatch(ck, bench, cfg.seed, cfg.every, cfg.slots,
                          targets=None if bench.task.outcome_labels is not None else cfg.targets,
                          zero_noise=cfg.source_noise == "zero", steering=steering)
    open_loop = control(ck, ControlConfig(**{**cfg.to_dict(), "search": warm_start}), bench)
    t_search = time.perf_counter() - t0
    elites = {row.target: _elite_actions(steering, row) for row in open_loop.itertuples()}
    fit = np.arange(*cfg.fit_episodes)
    target_ids = np.repeat(np.array([batch.targets.index(t) for t in cfg.targets]), len(fit))
    episodes = np.tile(fit, len(cfg.targets))
    schedule = np.stack([elites[batch.targets[t]] for t in target_ids])
    elite_actions = lambda obs, slot: schedule[np.arange(len(slot)), np.minimum(slot, cfg.slots - 1)]  # noqa: E731
    _, _, bc_obs, bc_act = play(batch, elite_actions, episodes, target_ids)
    # SB3 seeds and draws from the global python/numpy/torch RNGs (its design): `slfm control`
    # runs it in a process of its own, so nothing else shares them
    env = make_vec_env(batch, ppo.n_envs, ppo.train_episodes)
    model = sb3.PPO("MlpPolicy", env, n_steps=ppo.n_steps, batch_size=ppo.batch_size, n_epochs=ppo.n_epochs,
                    learning_rate=ppo.learning_rate, ent_coef=ppo.ent_coef, gamma=1.0, gae_lambda=1.0,
                    seed=cfg.seed, device="cpu", verbose=0)
    # a logger of no outputs: SB3's default one makes an empty SB3-<time> folder in the temp dir per run
    from stable_baselines3.common.logger import Logger
    model.set_logger(Logger(folder=None, output_formats=[]))
    bc_accuracy, bc_epochs = _behaviour_clone(model, bc_obs, bc_act, ppo.bc_epochs, cfg.seed)
    if ppo.bc_coef:
        _add_bc_term(model, bc_obs, bc_act, ppo.bc_coef, cfg.seed)

    def greedy(obs, slot):
        with torch.no_grad():
            return _actor_actions(model, torch.as_tensor(obs), steering.categorical).numpy()

    def score(episodes: np.ndarray):  # the greedy selector on every (target, episode) row, per target
        ids = np.repeat(np.array([batch.targets.index(t) for t in cfg.targets]), len(episodes))
        reward, routes, _, _ = play(batch, greedy, np.tile(episodes, len(cfg.targets)), ids)
        return [(reward[i * len(episodes):(i + 1) * len(episodes)], routes[i * len(episodes):(i + 1) * len(episodes)])
                for i in range(len(cfg.targets))]

    test = np.arange(*cfg.test_episodes)
    warm = score(test)  # the warm-started actor before PPO: what PPO's fine-tuning adds or loses
    t_bc = time.perf_counter() - t0 - t_search
    model.learn(total_timesteps=ppo.timesteps)
    t_ppo = time.perf_counter() - t0 - t_search - t_bc

    # in-sample: the selector's own success on the fit streams (the elites' is kept beside it)
    tested, fitted = score(test), score(fit)
    rows = []
    for target, (reward, routes), (fit_reward, _), (warm_reward, _) in zip(cfg.targets, tested, fitted, warm,
                                                                            strict=True):
        base = open_loop[open_loop.target == target].iloc[0].to_dict()
        rows.append({**base, "search": f"ppo (warm start: {warm_start}{ppo.variant})",
                     "open_loop_schedule": base["schedule"],
                     "open_loop_test_success": base["test_success"], "open_loop_fit_success": base["fit_success"],
                     "warm_start_test_success": float(warm_reward.mean()),
                     "schedule": "closed loop", "test_success": float(reward.mean()),
                     "fit_success": float(fit_reward.mean()),
                     bench.histogram_column: pd.Series(routes).value_counts().to_json(),
                     "test_hits": (reward > 0).tolist(), "handle_schedule": None, "noise_schedule": None,
                     "budget_candidates": None, "budget_fit_success": None, "budget_test_success": None,
                     **NO_PATH})  # the open-loop schedule's path is not the selector's
    timing = {"search_s": t_search, "bc_s": t_bc, "ppo_s": t_ppo, "bc_accuracy": bc_accuracy, "bc_epochs": bc_epochs,
              "total_s": time.perf_counter() - t0}
    return pd.DataFrame(rows), model, timing


def _elite_actions(steering, row) -> np.ndarray:
    """(slots,) options or (slots, d) noise vectors of an open-loop table row: the actions its selector clones."""
    if steering.categorical:
        return steering.parse_options(row.schedule)
    return row_plans(row).noise[0]
