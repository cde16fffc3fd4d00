"""Residual Mish MLPs: the encoder, the shared field and the source-prior head."""

from __future__ import annotations

import math

import torch
from torch import nn


class ResidualMLP(nn.Module):
    """Linear in, `depth` residual Mish layers of `width`, linear out."""

    def __init__(self, d_in: int, d_out: int, width: int, depth: int):
        super().__init__()
        self.inp = nn.Linear(d_in, width)
        self.layers = nn.ModuleList(nn.Linear(width, width) for _ in range(depth))
        self.out = nn.Linear(width, d_out)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.act(self.inp(x))
        for layer in self.layers:
            h = h + self.act(layer(h))
        return self.out(h)


def time_features(t: torch.Tensor, n_freq: int) -> torch.Tensor:
    """[t, sin(2^i pi t), cos(2^i pi t)] for i < n_freq; t has shape (B,)."""
    t = t[:, None]
    freqs = (2.0 ** torch.arange(n_freq, dtype=t.dtype, device=t.device)) * math.pi
    return torch.cat([t, torch.sin(t * freqs), torch.cos(t * freqs)], dim=-1)
