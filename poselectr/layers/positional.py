"""Fixed 2D sinusoidal positional encoding (DETR-style: half the channels for y, half for x)."""

from __future__ import annotations

import math

import torch


def sincos_2d(h: int, w: int, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """(h*w, dim) encoding, row-major nodes; dim must be divisible by 4."""
    if dim % 4:
        raise ValueError(f"2D sin-cos encoding needs dim divisible by 4, got {dim}")
    quarter = dim // 4
    freq = torch.exp(-math.log(temperature) * torch.arange(quarter, dtype=torch.float64) / quarter)
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    y = ys.reshape(-1, 1) * freq
    x = xs.reshape(-1, 1) * freq
    return torch.cat([y.sin(), y.cos(), x.sin(), x.cos()], dim=1).float()
