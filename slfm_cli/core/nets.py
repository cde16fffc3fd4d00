"""Residual Mish MLPs: the encoder, the shared field and the source-prior head."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, x tanh(softplus(x)). Under autograd: torch's fused kernel. Without it (sampling):
    the same function as x n / (n + 2), n = e^x (e^x + 2), which on CPU is ten times faster.

    The clamp keeps e^x out of the subnormal range: trained networks produce pre-activations
    far below -87, where e^x is subnormal and every following multiply takes a slow microcode
    path. Below -80 the result is x e^-80 (about -1.8e-35 |x|) instead of about 2x e^x: both
    vanish next to any activation of ordinary size.
    """
    if torch.is_grad_enabled() and x.requires_grad:
        return F.mish(x)
    n = _mish_n(x)
    return n.mul(x).div_(n.add_(2.0))


def add_mish(h: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """h + mish(y) without autograd, bit-identical to it in two fewer passes; overwrites y."""
    n = _mish_n(y)
    return h.addcdiv(y.mul_(n), n.add_(2.0))


def _mish_n(x: torch.Tensor) -> torch.Tensor:
    """n = e^x (e^x + 2) of the sampling Mish, with x clamped to [-80, 20] (see `mish`)."""
    e = x.clamp(-80.0, 20.0).exp_()
    return e.add(2.0).mul_(e)


class ResidualMLP(nn.Module):
    """Linear in, `depth` residual Mish layers of `width`, linear out."""

    def __init__(self, d_in: int, d_out: int, width: int, depth: int):
        super().__init__()
        self.inp = nn.Linear(d_in, width)
        self.layers = nn.ModuleList(nn.Linear(width, width) for _ in range(depth))
        self.out = nn.Linear(width, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(self.inp(x))

    def trunk(self, pre: torch.Tensor) -> torch.Tensor:
        """Everything after the input layer's affine map, from that map's output."""
        h = mish(pre)
        for layer in self.layers:
            h = h + mish(layer(h)) if torch.is_grad_enabled() else add_mish(h, layer(h))
        return self.out(h)


def time_features(t: torch.Tensor, n_freq: int) -> torch.Tensor:
    """[t, sin(2^i pi t), cos(2^i pi t)] for i < n_freq; t has shape (B,)."""
    t = t[:, None]
    freqs = (2.0 ** torch.arange(n_freq, dtype=t.dtype, device=t.device)) * math.pi
    return torch.cat([t, torch.sin(t * freqs), torch.cos(t * freqs)], dim=-1)
