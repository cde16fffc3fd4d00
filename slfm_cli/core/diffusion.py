"""Diffusion Policy (Chi et al.) in the harness: DDPM training, DDIM sampling, every draw the caller's.

Training as Diffusion Policy trains: the squared-cosine noise schedule (`squaredcos_cap_v2`) over
DIFFUSION_STEPS = 100 timesteps, epsilon prediction, loss ||eps_theta(a_k, k, s) - eps||^2
on a_k = sqrt(abar_k) a + sqrt(1 - abar_k) eps. The network is the flow methods' (a residual MLP
state encoder and a residual MLP over [a_k, time features of k / T, state embedding]), so a
comparison with FM and SL-FM isolates the generative process; `dp-unet` and `dp-unet-ddpm` put
Diffusion Policy's own 1-D temporal U-Net (FiLM-conditioned on the observation, `unet.py`) in its
place, as its published PushT numbers use. Observation history and action chunking are the task's,
as for every method.

The schedules are diffusers' (`DDPMScheduler.add_noise` for training, `DDIMScheduler.step` for
sampling); `DDIMScheduler.step` takes the caller's `variance_noise`, so no sampler draws a number
of its own. Two methods, one per sampler, over `model.n_steps` evenly spaced timesteps (default
10, as the flow methods' Euler steps; at most DIFFUSION_STEPS, refused above):
- `dp`: DDIM, deterministic (eta = 0); the only noise is the initial a_T, `eps` (B, d_a);
- `dp-ddpm`: ancestral (eta = 1: DDPM's posterior variance), a fresh normal at every step, all
  supplied as `eps` (B, d_a * (n_steps + 1)); with n_steps = 100 it is DDPM's own ancestral sampler.
The predicted clean action is clipped to +-CLIP_SAMPLE (normalised units) at every step, as Diffusion
Policy clips its [-1, 1]-scaled actions (our actions are z-scores, hence the wider range), and the
step's noise direction is recomputed from the clipped action (`use_clipped_model_output`), so a
sampling path stays consistent with what was clipped.

There are no handles: the protocol's intervention is noise resampling (the initial noise and, for
`ddpm`, every per-step noise of the window's calls come from the branch's own stream).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import ConfigError, RunConfig
from .method_contract import LossOutput, Method, SampleOutput, TrainDraws
from .nets import ResidualMLP, time_features
from .unet import GROUPS, ConditionalUnet1D

DIFFUSION_STEPS = 100
CLIP_SAMPLE = 5.0
BETA_SCHEDULE = "squaredcos_cap_v2"


class DiffusionPolicy(Method):
    """Diffusion Policy with the flow methods' residual MLP, DDIM sampling; see the module docstring."""

    label = "Diffusion Policy (DDIM)"
    has_handles = False
    eta = 0.0  # DDIM's stochasticity: 0 deterministic, 1 DDPM's ancestral variance

    def __init__(self, cfg: RunConfig, obs_dim: int, act_dim: int):
        super().__init__(cfg, obs_dim, act_dim)
        from diffusers import DDIMScheduler, DDPMScheduler

        self.encoder, self.field = self.networks(cfg, obs_dim, act_dim)
        common = dict(num_train_timesteps=DIFFUSION_STEPS, beta_schedule=BETA_SCHEDULE, clip_sample=True,
                      clip_sample_range=CLIP_SAMPLE, prediction_type="epsilon")
        self.train_schedule = DDPMScheduler(**common, variance_type="fixed_small")
        self.sampler = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
        self.check_config(cfg)
        self.sampler.set_timesteps(cfg.model.n_steps)

    @classmethod
    def check_config(cls, cfg: RunConfig) -> None:
        """The sampler visits a subset of the DIFFUSION_STEPS timesteps the network was trained on: more
        sampler steps than that cannot be honoured (they were once cut to DIFFUSION_STEPS without a word)."""
        if cfg.model.n_steps > DIFFUSION_STEPS:
            raise ConfigError(f"{cfg.method} samples with at most {DIFFUSION_STEPS} denoising steps (the timesteps "
                              f"it is trained on), not {cfg.model.n_steps} (model.n_steps or deploy --steps)")

    def networks(self, cfg: RunConfig, obs_dim: int, act_dim: int) -> tuple[nn.Module, nn.Module]:
        """The state encoder and the noise predictor: the flow methods' residual MLPs."""
        m = cfg.model
        return (ResidualMLP(obs_dim, m.width, m.width, m.depth),
                ResidualMLP(act_dim + 1 + 2 * m.time_features + m.width, act_dim, m.width, m.depth))

    @classmethod
    def weight_lower_bound(cls, cfg: RunConfig) -> int:
        """Its width x width matrices, as the flow methods': the encoder's residual and output layers, the
        noise predictor's input and residual layers."""
        m = cfg.model
        return (2 * m.depth + 2) * m.width**2

    @property
    def noise_dim(self) -> int:
        steps = len(self.sampler.timesteps)
        return self.act_dim * (1 if self.eta == 0.0 else steps + 1)

    @property
    def initial_noise_dim(self) -> int:
        """a_T alone: a noise selector sets the starting point; DDPM's per-step noise stays on the streams."""
        return self.act_dim

    def epsilon(self, x: torch.Tensor, k: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """eps_theta(a_k, k, s): the predicted noise of noisy actions x at integer timesteps k."""
        t = k.to(x.dtype) / DIFFUSION_STEPS
        return self.field(torch.cat([x, time_features(t, self.cfg.model.time_features), h], dim=-1))

    def loss(self, obs: torch.Tensor, a: torch.Tensor, draws: TrainDraws,
             labels: torch.Tensor | None = None) -> LossOutput:
        del labels
        T = DIFFUSION_STEPS
        k = (draws.t[:, 0] * T).long().clamp(0, T - 1)  # uniform timesteps from the caller's uniforms
        noise = draws.eps[:, 0]
        x_k = self.train_schedule.add_noise(a, noise, k)
        err = ((self.epsilon(x_k, k, self.encoder(obs)) - noise) ** 2).sum(-1).mean()
        return LossOutput(total=err, parts={"dp": err, "total": err})

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, handle_u: torch.Tensor, eps: torch.Tensor,
               handle: torch.Tensor | None = None, return_path: bool = False) -> SampleOutput:
        del handle_u
        if handle is not None and bool((handle > 0).any()):
            raise ValueError("handle out of range: Diffusion Policy has no handles (K=1)")
        B, d = obs.shape[0], self.act_dim
        if eps.shape != (B, self.noise_dim):
            raise ValueError(f"eps must have shape ({B}, {self.noise_dim}) (noise_dim), got {tuple(eps.shape)}")
        h = self.encoder(obs)
        x = eps[:, :d]
        path = [x]
        for i, k in enumerate(self.sampler.timesteps):
            kk = torch.full((B,), int(k), dtype=torch.long, device=obs.device)
            noise = eps[:, d * (i + 1): d * (i + 2)] if self.eta else None
            # the clipped clean action also gives the noise the step moves along (as DDPM's posterior uses
            # the clipped x0): with the raw prediction a few rows ran off to |x| ~ 1e3 and NaN
            x = self.sampler.step(self.epsilon(x, kk, h), int(k), x, eta=self.eta, use_clipped_model_output=True,
                                  variance_noise=noise).prev_sample
            if return_path:
                path.append(x)
        return SampleOutput(action=x, handle=torch.zeros(B, dtype=torch.long, device=obs.device),
                            source=eps[:, :d], probs=obs.new_ones(B, 1),
                            path=torch.stack(path) if return_path else None)


class DiffusionPolicyDDPM(DiffusionPolicy):
    """The same network and training, sampled ancestrally with fresh caller-supplied noise at every step."""

    label = "Diffusion Policy (DDPM)"
    eta = 1.0


class DiffusionPolicyUNet(DiffusionPolicy):
    """Diffusion Policy's own noise predictor: the 1-D temporal U-Net over the action chunk, FiLM-conditioned
    on the step and the raw (normalised) observation history, with no state encoder (`unet.py`); DDIM."""

    label = "Diffusion Policy (U-Net, DDIM)"

    def networks(self, cfg: RunConfig, obs_dim: int, act_dim: int) -> tuple[nn.Module, nn.Module]:
        chunk, width = cfg.data.action_chunk, cfg.model.width
        if act_dim % chunk:
            raise ConfigError(f"{cfg.method} needs the action dimension ({act_dim}) to be a multiple of "
                              f"data.action_chunk ({chunk})")
        if width % GROUPS:
            raise ConfigError(f"{cfg.method} needs model.width to be a multiple of {GROUPS} (GroupNorm groups), "
                              f"got {width}")
        return nn.Identity(), ConditionalUnet1D(act_dim // chunk, obs_dim, width)

    @classmethod
    def weight_lower_bound(cls, cfg: RunConfig) -> int:
        return ConditionalUnet1D.weight_lower_bound(cfg.model.width)

    def epsilon(self, x: torch.Tensor, k: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self.field(x, k, h)


class DiffusionPolicyUNetDDPM(DiffusionPolicyUNet):
    """The U-Net sampled ancestrally (DDPM), as Diffusion Policy's published PushT runs sample."""

    label = "Diffusion Policy (U-Net, DDPM)"
    eta = 1.0
