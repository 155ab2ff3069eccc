"""Polynomial graph convolution on a fixed grid: the paper's Legendre convolution block.

Y = act(concat_k(alpha_k P_k X) W) + X, with P_k the fixed (N, N) polynomial matrices of the
rescaled Laplacian, alpha_k learnable per-order gains and W a linear map from (K+1) D to D. The
stacked matrices are one ((K+1) N, N) buffer so the propagation is a single MatMul against a
constant, which ONNX keeps as an initializer and int8 quantization handles like any MatMul.
"""

from __future__ import annotations

import torch
from torch import nn

from poselectr.layers.graph import grid_laplacian
from poselectr.layers.polynomial import BASES


class PolynomialGraphConv(nn.Module):
    """One Legendre (or Chebyshev) graph convolution layer with a residual connection.

    Args:
        dim: feature width D.
        grid: (h, w) of the feature grid (N = h * w nodes).
        order: polynomial order K (K + 1 terms).
        basis: "legendre" or "chebyshev".
        dropout: dropout on the layer output before the residual.
    """

    def __init__(
        self, *, dim: int, grid: tuple[int, int], order: int, basis: str = "legendre",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if basis not in BASES:
            raise ValueError(f"unknown graph basis {basis!r}; choose one of {', '.join(BASES)}")
        h, w = grid
        polys = BASES[basis](grid_laplacian(h, w), order)  # (K+1, N, N) float64
        self.basis = basis
        self.order = order
        self.num_nodes = h * w
        self.register_buffer(
            "polynomials", torch.as_tensor(polys, dtype=torch.float32).reshape(-1, h * w)
        )
        self.alpha = nn.Parameter(torch.ones(order + 1))
        self.norm = nn.LayerNorm(dim)
        self.proj = nn.Linear((order + 1) * dim, dim)
        self.act = nn.GELU()
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, D) node features -> (B, N, D)."""
        b, n, d = x.shape
        if n != self.num_nodes:
            raise ValueError(f"graph conv built for {self.num_nodes} nodes, got {n}")
        k1 = self.order + 1
        h = self.norm(x)
        prop = torch.matmul(self.polynomials, h)  # (B, (K+1) N, D)
        prop = prop.reshape(b, k1, n, d) * self.alpha.view(1, k1, 1, 1)
        prop = prop.permute(0, 2, 1, 3).reshape(b, n, k1 * d)  # concat over orders
        return x + self.drop(self.act(self.proj(prop)))
