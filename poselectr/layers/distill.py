"""Self-attention distilling (Informer, Zhou et al. 2021) on a 2D feature grid.

Conv3x3 -> BatchNorm -> ELU -> MaxPool(3, stride 2, pad 1): halves H and W between attention
blocks. Keeping the tokens a grid keeps the graph block's Laplacian exact.
"""

from __future__ import annotations

import torch
from torch import nn


class DistillingLayer(nn.Module):
    """Halve a (B, D, H, W) grid -> (B, D, ceil(H/2), ceil(W/2)).

    Args:
        dim: channels D (unchanged).
    """

    def __init__(self, *, dim: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(dim, dim, kernel_size=3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(dim)
        self.act = nn.ELU()
        self.pool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.act(self.norm(self.conv(x))))
