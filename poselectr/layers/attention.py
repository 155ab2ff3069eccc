"""Spatial self-attention block with a switchable normalizer (sparsemax, or softmax).

Pre-norm transformer block over the tokens of a feature grid: x + MHA(LN(x)), then
x + FFN(LN(x)). The attention map is normalizer(q k^T / sqrt(d)) as in the paper's SFA.
"""

from __future__ import annotations

import torch
from torch import nn

from poselectr.layers.sparsemax import sparsemax, sparsemax_fixed_point

NORMALIZERS = {"sparsemax": sparsemax, "softmax": lambda x, dim=-1: torch.softmax(x, dim=dim)}


class SpatialSelfAttention(nn.Module):
    """Multi-head self-attention whose map is normalized by sparsemax or softmax.

    Args:
        dim: token width D.
        heads: number of heads (D divisible by heads).
        normalizer: "sparsemax" or "softmax".
    """

    def __init__(self, *, dim: int, heads: int, normalizer: str = "sparsemax") -> None:
        super().__init__()
        if normalizer not in NORMALIZERS:
            raise ValueError(
                f"unknown attention normalizer {normalizer!r}; choose {', '.join(NORMALIZERS)}"
            )
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.normalizer = normalizer
        self._normalize = NORMALIZERS[normalizer]
        # None: the exact sort form (training, evaluation). The exporter sets a step count while
        # it traces, to write the sort-free fixed point (see export.onnx_export).
        self.fixed_point_steps: int | None = None
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def attention_map(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, D) -> (B, heads, N, N) attention weights (rows sum to 1)."""
        q, k, _ = self._split(x)
        return self._attend(q, k)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, D) -> (B, N, D)."""
        b, n, d = x.shape
        q, k, v = self._split(x)
        y = torch.matmul(self._attend(q, k), v).transpose(1, 2).reshape(b, n, d)
        return self.out(y)

    def scores(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, D) -> (B, heads, N, N) scaled scores q k^T / sqrt(d), before normalizing."""
        q, k, _ = self._split(x)
        return self._scores(q, k)

    def _scores(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.matmul(q, k.transpose(-2, -1)) * self.scale

    def _attend(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        s = self._scores(q, k)
        if self.normalizer == "sparsemax" and self.fixed_point_steps is not None:
            return sparsemax_fixed_point(s, -1, self.fixed_point_steps)
        return self._normalize(s, dim=-1)

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return qkv[0], qkv[1], qkv[2]


class AttentionBlock(nn.Module):
    """Pre-norm block: x + SSA(LN(x)); x + FFN(LN(x)).

    Args:
        dim: token width D; heads: attention heads; ffn_ratio: FFN hidden width / D;
        normalizer: "sparsemax" or "softmax"; dropout: on both residual branches.
    """

    def __init__(
        self, *, dim: int, heads: int, ffn_ratio: float = 2.0, normalizer: str = "sparsemax",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        hidden = int(dim * ffn_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SpatialSelfAttention(dim=dim, heads=heads, normalizer=normalizer)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, D) -> (B, N, D)."""
        x = x + self.drop(self.attn(self.norm1(x)))
        return x + self.drop(self.ffn(self.norm2(x)))
