"""Diffusion Policy (slfm_cli/core/diffusion.py): the schedule, the samplers against an analytic oracle, the
noise each sampler takes. The method contract (reruns, batch invariance, branches, checkpoints) is checked
for `dp` and `dp-ddpm` with every other registered method in tests/test_method_contract.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from slfm_cli.core import rng
from slfm_cli.core.config import ConfigError, build
from slfm_cli.core.diffusion import DIFFUSION_STEPS, DiffusionPolicy, DiffusionPolicyDDPM
from slfm_cli.core.method_contract import TrainDraws
from slfm_cli.core.methods import build_policy
from slfm_cli.core.unet import ConditionalUnet1D, step_embedding
from tasks.registry import get_task

OBS, ACT = 6, 4


def _policy(method: str, n_steps: int = 10, chunk: int = 4, act: int = ACT, width: int = 16):
    task = get_task("avoiding")
    cfg = build("avoiding", method, 0, task.defaults(),
                overrides={"model": {"width": width, "depth": 1, "head_depth": 0, "n_steps": n_steps},
                           "data": {"action_chunk": chunk, "execute_steps": 1}})
    return build_policy(cfg, OBS, act)


def _normal(n: int, dim: int, purpose: str) -> torch.Tensor:
    return torch.from_numpy(rng.normal(0, np.arange(n), 0, purpose, dim)).float()


def test_the_noise_schedule_is_diffusion_policys_squared_cosine():
    policy = _policy("dp")
    s = 0.008
    abar = lambda t: math.cos((t / DIFFUSION_STEPS + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    betas = [min(1 - abar(i + 1) / abar(i), 0.999) for i in range(DIFFUSION_STEPS)]
    expected = np.cumprod(1 - np.array(betas))
    got = policy.train_schedule.alphas_cumprod.double().numpy()
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-7)
    assert policy.sampler.timesteps.tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def test_the_training_target_is_the_noise_of_the_forward_process():
    policy = _policy("dp")
    a, eps = _normal(8, ACT, "test/a"), _normal(8, ACT, "test/eps")
    k = torch.tensor([0, 5, 20, 50, 70, 90, 98, 99])
    abar = policy.train_schedule.alphas_cumprod[k][:, None]
    x_k = policy.train_schedule.add_noise(a, eps, k)
    assert torch.allclose(x_k, abar.sqrt() * a + (1 - abar).sqrt() * eps, atol=1e-6)
    # the loss with an oracle network that predicts the true noise is zero
    policy.epsilon = lambda x, kk, h: (x - policy.train_schedule.alphas_cumprod[kk][:, None].sqrt() * a) / (
        1 - policy.train_schedule.alphas_cumprod[kk][:, None]).sqrt()
    draws = TrainDraws(eps=eps[:, None], t=(k.double()[:, None] + 0.5) / DIFFUSION_STEPS, handle_u=torch.zeros(8))
    assert float(policy.loss(torch.zeros(8, OBS), a, draws).total) < 1e-8


@pytest.mark.parametrize("method", ["dp", "dp-ddpm", "dp-unet", "dp-unet-ddpm"])
def test_a_perfect_noise_predictor_samples_the_data_point(method):
    """One-point data c: the optimal eps(x, k) = (x - sqrt(abar_k) c) / sqrt(1 - abar_k) predicts x_0 = c at
    every step, so both samplers must end at c, from any initial (and per-step) noise."""
    policy = _policy(method)
    c = torch.tensor([0.5, -1.0, 2.0, 0.0])
    abar = policy.sampler.alphas_cumprod
    policy.epsilon = lambda x, k, h: (x - abar[k][:, None].sqrt() * c) / (1 - abar[k][:, None]).sqrt()
    eps = 3.0 * _normal(5, policy.noise_dim, "test/sample")
    out = policy.sample(torch.zeros(5, OBS), torch.zeros(5), eps)
    assert torch.allclose(out.action, c.expand(5, -1), atol=1e-4)


def test_each_sampler_takes_the_noise_it_uses():
    ddim, ddpm = _policy("dp"), _policy("dp-ddpm")
    assert isinstance(ddim, DiffusionPolicy) and isinstance(ddpm, DiffusionPolicyDDPM)
    assert ddim.noise_dim == ACT and ddpm.noise_dim == ACT * 11
    ddpm.load_state_dict(ddim.state_dict())
    obs = _normal(3, OBS, "test/obs")
    eps = _normal(3, ddpm.noise_dim, "test/eps")
    later = eps.clone()
    later[:, ACT:] = _normal(3, ddpm.noise_dim - ACT, "test/other")
    # DDIM reads only the initial noise; DDPM's per-step noise changes its sample
    assert torch.equal(ddim.sample(obs, torch.zeros(3), eps[:, :ACT]).action,
                       ddim.sample(obs, torch.zeros(3), later[:, :ACT]).action)
    assert not torch.equal(ddpm.sample(obs, torch.zeros(3), eps).action,
                           ddpm.sample(obs, torch.zeros(3), later).action)
    path = ddim.sample(obs, torch.zeros(3), eps[:, :ACT], return_path=True).path
    assert path.shape == (11, 3, ACT) and torch.equal(path[0], eps[:, :ACT])


def test_a_forced_handle_is_refused():
    policy = _policy("dp")
    with pytest.raises(ValueError, match="no handles"):
        policy.sample(torch.zeros(2, OBS), torch.zeros(2), torch.zeros(2, ACT), handle=torch.tensor([1, -1]))


def test_the_unet_step_embedding_is_diffusion_policys_sinusoid():
    k = torch.tensor([0, 7, 99])
    emb = step_embedding(k, 8)
    w = [10000.0 ** (-i / 3) for i in range(4)]
    expected = [[math.sin(kk * wi) for wi in w] + [math.cos(kk * wi) for wi in w] for kk in (0, 7, 99)]
    assert torch.allclose(emb, torch.tensor(expected), atol=1e-5)


@pytest.mark.parametrize("chunk", [1, 3, 16])
def test_the_unet_runs_any_chunk_and_keeps_its_shape(chunk):
    """Chunks that are not a multiple of 4 steps are edge-padded inside and cropped back."""
    unet = ConditionalUnet1D(d_step=2, cond_dim=OBS, width=16)
    x = _normal(3, 2 * chunk, "test/x")
    out = unet(x, torch.tensor([0, 50, 99]), _normal(3, OBS, "test/obs"))
    assert out.shape == (3, 2 * chunk) and torch.isfinite(out).all()


def test_the_unet_is_conditioned_on_the_step_and_the_observation_through_film():
    policy = _policy("dp-unet", chunk=4, act=8)
    x, obs = _normal(2, 8, "test/x"), _normal(2, OBS, "test/obs")
    k = torch.tensor([10, 10])
    base = policy.epsilon(x, k, policy.encoder(obs))
    assert not torch.allclose(base, policy.epsilon(x, k + 40, policy.encoder(obs)))
    assert not torch.allclose(base, policy.epsilon(x, k, policy.encoder(obs + 1.0)))
    for module in policy.field.modules():  # with every FiLM map zeroed, the condition no longer reaches it
        if hasattr(module, "film"):
            torch.nn.init.zeros_(module.film.weight)
    zeroed = policy.epsilon(x, k, policy.encoder(obs))
    assert torch.equal(zeroed, policy.epsilon(x, k + 40, policy.encoder(obs + 1.0)))


def test_the_unet_has_diffusion_policys_pusht_channels_at_width_256():
    unet = ConditionalUnet1D(d_step=2, cond_dim=10, width=256)
    convs = [m.out_channels for m in unet.down.modules() if isinstance(m, torch.nn.Conv1d) and m.kernel_size == (5,)]
    assert sorted(set(convs)) == [256, 512, 1024]
    weights = sum(p.numel() for p in unet.parameters())
    assert weights >= ConditionalUnet1D.weight_lower_bound(256)


def test_the_unet_refuses_what_it_cannot_shape():
    with pytest.raises(ConfigError, match="multiple of data.action_chunk"):
        _policy("dp-unet", chunk=3, act=8)
    with pytest.raises(ConfigError, match="multiple of 8"):
        _policy("dp-unet", chunk=4, act=8, width=12)


# --- more sampler steps than the network was trained on: refused, never cut silently ----------------

def test_more_sampler_steps_than_training_timesteps_are_refused():
    from slfm_cli.core.methods import checked_method

    for method in ("dp", "dp-ddpm"):
        cfg = build("crossing", method, 0, get_task("crossing").defaults(),
                    overrides={"model": {"n_steps": DIFFUSION_STEPS + 1}})
        with pytest.raises(ConfigError, match=f"at most {DIFFUSION_STEPS} denoising steps"):
            checked_method(method).check_config(cfg)
        with pytest.raises(ConfigError, match=f"not {DIFFUSION_STEPS + 1}"):
            build_policy(cfg, 1, 2)
    cfg = build("crossing", "dp", 0, get_task("crossing").defaults(), overrides={"model": {"n_steps": DIFFUSION_STEPS}})
    assert len(build_policy(cfg, 1, 2).sampler.timesteps) == DIFFUSION_STEPS  # the most it has: honoured


def test_train_deploy_and_sweep_refuse_steps_a_diffusion_policy_cannot_take(tmp_path):
    from cli_errors import single_error
    from typer.testing import CliRunner

    from slfm_cli.cli import app

    runner = CliRunner()
    tiny = ["--task", "crossing", "--seed", "0", "--epochs", "1", "--no-progress", "--set", "model.width=16",
            "--set", "data.n_samples=64"]
    single_error(runner.invoke(app, ["train", "--method", "dp", "--out", str(tmp_path / "big"), *tiny, "--set",
                                     "model.n_steps=1000"]), "at most 100 denoising steps")
    assert not (tmp_path / "big" / "model.safetensors").exists()
    assert runner.invoke(app, ["train", "--method", "dp", "--out", str(tmp_path / "run"), *tiny]).exit_code == 0
    single_error(runner.invoke(app, ["deploy", "--checkpoint", str(tmp_path / "run"), "--out", str(tmp_path / "res"),
                                     "--steps", "101", "--samples", "10", "--no-progress"]),
                 "at most 100 denoising steps", "not 101")
    assert not list((tmp_path / "res").glob("*.parquet"))
    single_error(runner.invoke(app, ["sweep", "--task", "crossing", "--methods", "fm,dp", "--seeds", "0", "--runs",
                                     str(tmp_path / "runs"), "--results", str(tmp_path / "sw"), "--vary",
                                     "model.n_steps=50,101"]), "not 101")
    assert not (tmp_path / "runs").exists()
