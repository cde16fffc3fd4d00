"""Residual Mish MLPs: the encoder, the shared field and the source-prior head."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish, x tanh(softplus(x)). Under autograd: torch's fused kernel. Without it (sampling):
    the same function as x n / (n + 2), n = e^x (e^x + 2), which on CPU is several times faster
    than torch's kernel, whose softplus takes slow paths for the large negative pre-activations
    trained networks produce (differences ~1e-7)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return F.mish(x)
    e = torch.exp(x.clamp(max=20.0))
    n = e * (e + 2.0)
    return x * n / (n + 2.0)


class ResidualMLP(nn.Module):
    """Linear in, `depth` residual Mish layers of `width`, linear out."""

    def __init__(self, d_in: int, d_out: int, width: int, depth: int):
        super().__init__()
        self.inp = nn.Linear(d_in, width)
        self.layers = nn.ModuleList(nn.Linear(width, width) for _ in range(depth))
        self.out = nn.Linear(width, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = mish(self.inp(x))
        for layer in self.layers:
            h = h + mish(layer(h))
        return self.out(h)


def time_features(t: torch.Tensor, n_freq: int) -> torch.Tensor:
    """[t, sin(2^i pi t), cos(2^i pi t)] for i < n_freq; t has shape (B,)."""
    t = t[:, None]
    freqs = (2.0 ** torch.arange(n_freq, dtype=t.dtype, device=t.device)) * math.pi
    return torch.cat([t, torch.sin(t * freqs), torch.cos(t * freqs)], dim=-1)
