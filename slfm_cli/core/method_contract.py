"""The contract between the harness and a method: what a policy class implements to be trained,
deployed, intervened on, controlled, swept and reported by slfm.

Writing a method
----------------
A method is a subclass of `Method` (usually of `slfm_cli.core.policy.FlowPolicy`, which already
implements a flow-matching loss and an Euler sampler over a state encoder and one shared field;
override its `source` to change the source, or `loss` / `sample` to change more). It is made known
to slfm by an entry point of the group `slfm.methods` in the package that holds it::

    [project.entry-points."slfm.methods"]
    fm-scaled = "slfm_noise_scaled:NoiseScaledFM"

Once that package is installed, `--method fm-scaled` works in `slfm train`, the checkpoint it
writes is deployed, intervened on and controlled as any other, `slfm sweep --methods` accepts it
and `slfm report` labels its rows with `label`. The built-in methods register in the same way
(slfm's own pyproject.toml); `slfm methods` lists what is registered. `examples/slfm-noise-scaled`
is a complete example.

What a method implements
------------------------
- `__init__(cfg, obs_dim, act_dim)`: build the networks from the run's `RunConfig` (read the
  generic config fields; a method has no config section of its own). The harness calls it inside
  `torch.random.fork_rng` seeded with the run seed, so default weight initialisation is the one
  place where torch's global generator may be used: what it leaves behind is discarded.
- `loss(obs, a, draws, labels=None) -> LossOutput`: the training loss of a batch of normalised
  states `obs` (B, obs_dim) and action chunks `a` (B, act_dim), with every random number it needs
  taken from `draws` (`TrainDraws`: source noise, path times, handle uniforms).
- `sample(obs, handle_u, eps, handle=None, return_path=False) -> SampleOutput`: actions for a batch
  of states from the caller's handle uniforms `handle_u` (B,) and source noise `eps`
  (B, noise_dim). `handle[i] >= 0` forces handle z = handle[i]; -1 (or `handle=None`) samples z
  freely, by the inverse CDF of `handle_u[i]`. A method without handles ignores `handle_u` and
  treats every row as free.
- class attributes: `has_handles` (the protocol may force z: interventions change it, the
  controller plans it), `label` (the report's name of the method), `change_kind` (the name of
  the intervention that changes the handle).
- optionally `fit_source(actions, seed)` (a data-dependent source fitted before training, with
  randomness from `slfm_cli.core.rng` streams keyed by `seed`), `noise_dim` (how many normals
  `sample` takes per row, at most 65536; a DDPM sampler that draws fresh noise at each of its steps
  asks for them all here), `initial_noise_dim` (the leading part of `eps` that starts the sampler,
  what a noise selector sets; default `noise_dim`), `weight_lower_bound(cfg)` (for the memory check
  before training) and `check_config(cfg)` (refuse a config the method cannot honour, e.g. more
  sampler steps than it has).
- names: the entry point's name names run folders and tables (letters, digits, . _ + -); `label`
  is printable text without | ` < > (it stands in Markdown tables) and differs from every other
  method's label and name; `change_kind` is not one of RESERVED_CHANGE_KINDS.

What a method may not do
------------------------
Draw random numbers of its own or touch global random state (torch's, numpy's, Python's
`random`) in `loss`, `sample` or `fit_source`: every number comes from the caller, so that a run
repeats bit for bit, an episode draws the same alone or in a batch, and two branches that share a
prefix share every draw until the intervention. The registry checks this when a method is first
selected (the contract's checks on a small policy at the commands' batch sizes and call counts, run
twice under different global generator states) and on every call of a plugin's policy (the global
generators must not move), and refuses a method that changes global state or gives other numbers
for the same draws (`slfm_cli.core.methods`). Each output row may
depend only on its own input row (`sample_rows` pads calls so that the numerical kernels keep
this too). The harness checks every registered method against this contract
(tests/test_method_contract.py).

A method keeps its state in parameters and buffers (a checkpoint stores `state_dict()` and the
config), so a checkpoint loads back by rebuilding the class from the stored config.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch
from torch import nn

from .config import RunConfig


@dataclass
class LossOutput:
    total: torch.Tensor  # the scalar the optimiser minimises
    parts: dict[str, torch.Tensor]  # named terms, logged per epoch in train_log.parquet


@dataclass
class TrainDraws:
    """The random numbers one training step consumes (all supplied by the caller)."""

    eps: torch.Tensor  # (B, K, d_a) source noise, one per handle
    t: torch.Tensor  # (B, K) path times in [0, 1]
    handle_u: torch.Tensor  # (B,) uniforms for the one-handle estimator


@dataclass
class SampleOutput:
    action: torch.Tensor  # (B, d_a) the sampled (normalised) action chunk
    handle: torch.Tensor  # (B,) long, the handle each row used (0 without handles)
    source: torch.Tensor  # (B, d) the point the sampler started from (SL-FM: the lifted source)
    probs: torch.Tensor  # (B, K) pi(.|s), the free-sampling handle distribution (ones (B, 1) without handles)
    path: torch.Tensor | None  # (n_steps + 1, B, d) the sampler's path, when requested


# The intervention names the protocol gives its controls and the handle-free methods' interventions; a
# method's `change_kind` must be none of them (its rows would be pooled with those)
RESERVED_CHANGE_KINDS = ("same_handle", "same_noise", "noise_resample", "same_handle_new_noise")


class Method(nn.Module, abc.ABC):
    """The base of every method: see the module docstring for the contract."""

    label: str | None = None  # the report's name; None: the registered name
    has_handles: bool = True
    change_kind: str = "change_handle"  # the intervention that changes the handle

    def __init__(self, cfg: RunConfig, obs_dim: int, act_dim: int):
        super().__init__()
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.n_handles = cfg.model.n_handles if self.has_handles else 1  # a handle-free source is one component

    @property
    def noise_dim(self) -> int:
        """Standard normals `sample` takes per row as `eps`."""
        return self.act_dim

    @property
    def initial_noise_dim(self) -> int:
        """The leading entries of `eps` that make the sampler's starting point: the noise a selector sets
        through `slfm control --interface noise`. A sampler that also draws fresh noise at its steps (DDPM)
        returns the size of its initial draw; the per-step rest stays on the caller's streams."""
        return self.noise_dim

    @classmethod
    def weight_lower_bound(cls, cfg: RunConfig) -> int:
        """A lower bound on the weights of the policy cfg builds (0: unknown, no memory check)."""
        del cfg
        return 0

    @classmethod
    def check_config(cls, cfg: RunConfig) -> None:
        """Raise a ConfigError for a config this method cannot honour (checked before any training or
        deployment, and by `slfm sweep` before any job)."""
        del cfg

    def fit_source(self, actions: torch.Tensor, seed: int) -> None:
        """Fit a data-dependent source to the normalised training actions before training."""

    @abc.abstractmethod
    def loss(self, obs: torch.Tensor, a: torch.Tensor, draws: TrainDraws,
             labels: torch.Tensor | None = None) -> LossOutput:
        """The training loss of a batch; `labels` are the dataset's handle labels where it has them."""

    @abc.abstractmethod
    def sample(self, obs: torch.Tensor, handle_u: torch.Tensor, eps: torch.Tensor,
               handle: torch.Tensor | None = None, return_path: bool = False) -> SampleOutput:
        """Actions for a batch of states, from the caller's draws (see the module docstring)."""


# Rows per policy evaluation in closed-loop rollouts. CPU GEMM kernels (MKL here) take a different
# path, with different rounding, for calls of very few rows (up to 11 rows on an Intel Xeon of the
# Sapphire Rapids class, AVX-512; every call size from 12 to 960 gave each row the same bits), so an
# episode alone would not replay bit for bit what it did inside a batch. Every call is padded to a
# multiple of ROW_TILE rows, which keeps each row's numbers independent of which and how many other
# rows share its call (tested) while a full batch still runs as one large GEMM per layer. 32 leaves
# a margin for CPUs whose small-call path reaches further.
ROW_TILE = 32


def sample_rows(policy: Method, obs: torch.Tensor, handle_u: torch.Tensor, eps: torch.Tensor,
                handle: torch.Tensor | None = None) -> SampleOutput:
    """`policy.sample` on rows padded to a multiple of ROW_TILE: batch-invariant."""
    n = obs.shape[0]
    pad = (-n) % ROW_TILE
    if pad:
        idx = torch.cat([torch.arange(n), torch.full((pad,), n - 1, dtype=torch.long)])
        obs, handle_u, eps = obs[idx], handle_u[idx], eps[idx]
        handle = handle[idx] if handle is not None else None
    out = policy.sample(obs, handle_u, eps, handle=handle)
    return SampleOutput(action=out.action[:n], handle=out.handle[:n], source=out.source[:n],
                        probs=out.probs[:n], path=None)
