"""Sparsemax (Martins & Astudillo, 2016): the Euclidean projection onto the probability simplex.

Written for export: the threshold uses tau = max_k (S_k - 1) / k, where S_k is the sum of the k
largest entries. That identity holds because sum_i max(z_i - tau, 0) = 1 >= S_k - k * tau for
every k, with equality at the support size, so no support mask or gather is needed: the graph is
TopK (k = row length, a constant) + CumSum + Div + ReduceMax + Sub + Relu, all standard ONNX ops.
"""

from __future__ import annotations

import torch


def sparsemax(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Sparsemax along `dim`.

    Args:
        x: (..., n, ...) scores, any float dtype (computed in at least float32).
        dim: axis to normalize.

    Returns:
        Same shape as `x`: non-negative, sums to 1 along `dim`, with exact zeros.
    """
    dtype = x.dtype
    z = x.float() if dtype in (torch.float16, torch.bfloat16) else x
    z = z.transpose(dim, -1)
    n = z.shape[-1]
    z_sorted = torch.topk(z, k=n, dim=-1, sorted=True).values
    k = torch.arange(1, n + 1, device=z.device, dtype=z.dtype)
    tau = ((z_sorted.cumsum(dim=-1) - 1.0) / k).amax(dim=-1, keepdim=True)
    return torch.relu(z - tau).transpose(dim, -1).to(dtype)


class Sparsemax(torch.nn.Module):
    """Module form of `sparsemax`."""

    def __init__(self, dim: int = -1) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return sparsemax(x, self.dim)
