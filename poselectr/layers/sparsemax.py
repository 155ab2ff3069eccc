"""Sparsemax (Martins & Astudillo, 2016): the Euclidean projection onto the probability simplex.

Written for export: the threshold uses tau = max_k (S_k - 1) / k, where S_k is the sum of the k
largest entries. That identity holds because sum_i max(z_i - tau, 0) = 1 >= S_k - k * tau for
every k, with equality at the support size, so no support mask or gather is needed: the graph is
TopK (k = row length, a constant) + CumSum + Div + ReduceMax + Sub + Relu, all standard ONNX ops.

`sparsemax_fixed_point` is the sort-free form the exporter writes where it is faster: Michelot's
fixed point, unrolled a fixed number of steps. ONNX Runtime's TopK (a full sort per row) was 12%
of the int8 edge model's time; 8 unrolled steps run in 0.42x its time on 4 x 64 x 64 scores
(benchmarks/sparsemax_forms.py). It is exact once the steps reach the fixed point, which
`fixed_point_steps` counts on real scores so the exporter can pick enough of them.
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


def sparsemax_fixed_point(x: torch.Tensor, dim: int = -1, steps: int = 8) -> torch.Tensor:
    """Sparsemax by `steps` unrolled iterations of Michelot's fixed point (no sort, no gather).

    tau starts at max - 1 (a lower bound: the top entry alone leaves at most 1 of mass) and
    iterates tau <- (sum_{z > tau} z - 1) / #{z > tau}. tau only rises and the support only
    shrinks, so after `fixed_point_steps(x)` or more steps the result is the exact sparsemax;
    with fewer, tau is still a lower bound: rows keep a little extra mass and support.

    Args:
        x: (..., n, ...) scores; dim: axis to normalize; steps: unrolled iterations (>= 1).

    Returns:
        Same shape as `x`, non-negative, zero outside the support.
    """
    if steps < 1:
        raise ValueError(f"sparsemax_fixed_point needs steps >= 1, got {steps}")
    dtype = x.dtype
    z = x.float() if dtype in (torch.float16, torch.bfloat16) else x
    z = z.transpose(dim, -1)
    tau = z.amax(dim=-1, keepdim=True) - 1.0
    for _ in range(steps):
        support = (z > tau).to(z.dtype)
        tau = ((support * z).sum(dim=-1, keepdim=True) - 1.0) / support.sum(dim=-1, keepdim=True)
    return torch.relu(z - tau).transpose(dim, -1).to(dtype)


@torch.no_grad()
def fixed_point_steps(x: torch.Tensor, dim: int = -1, max_steps: int | None = None) -> int:
    """Steps `sparsemax_fixed_point` needs to be exact on every row of `x` (float64 iteration).

    Args:
        x: (..., n, ...) scores; dim: axis to normalize.
        max_steps: give up here (default n, the bound: each step drops an entry from the support).

    Returns:
        The smallest step count whose tau equals the exact one (to 1e-9 relative) on all rows.
    """
    z = x.detach().double().transpose(dim, -1).reshape(-1, x.shape[dim])
    n = z.shape[-1]
    z_sorted = torch.sort(z, dim=-1, descending=True).values
    k = torch.arange(1, n + 1, dtype=z.dtype)
    exact = ((z_sorted.cumsum(dim=-1) - 1.0) / k).amax(dim=-1, keepdim=True)
    tol = 1e-9 * (1.0 + exact.abs())
    tau = z.amax(dim=-1, keepdim=True) - 1.0
    for step in range(1, (max_steps or n) + 1):
        support = (z > tau).to(z.dtype)
        tau = ((support * z).sum(dim=-1, keepdim=True) - 1.0) / support.sum(dim=-1, keepdim=True)
        if bool(((tau - exact).abs() <= tol).all()):
            return step
    return max_steps or n


class Sparsemax(torch.nn.Module):
    """Module form of `sparsemax`."""

    def __init__(self, dim: int = -1) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return sparsemax(x, self.dim)
