"""The feature grid as a graph: 4-neighbour adjacency and its normalized Laplacian.

Nodes are grid cells in row-major order (node = row * w + col), matching
`tokens = grid.flatten(2).transpose(1, 2)` of a (B, C, h, w) tensor.
"""

from __future__ import annotations

import numpy as np


def grid_adjacency(h: int, w: int) -> np.ndarray:
    """(h*w, h*w) float64 0/1 adjacency of the 4-neighbour grid, row-major nodes."""
    if h < 1 or w < 1:
        raise ValueError(f"grid must be at least 1x1, got {h}x{w}")
    n = h * w
    a = np.zeros((n, n), dtype=np.float64)
    idx = np.arange(n).reshape(h, w)
    right = (idx[:, :-1].ravel(), idx[:, 1:].ravel())
    down = (idx[:-1, :].ravel(), idx[1:, :].ravel())
    for i, j in (right, down):
        a[i, j] = 1.0
        a[j, i] = 1.0
    return a


def normalized_laplacian(a: np.ndarray) -> np.ndarray:
    """L = I - D^-1/2 A D^-1/2 of an (N, N) adjacency.

    An isolated node (degree 0, only on a 1x1 grid) gets an all-zero row rather than a division
    by zero, so L stays positive semi-definite.
    """
    deg = a.sum(axis=1)
    with np.errstate(divide="ignore"):
        inv_sqrt = np.where(deg > 0, 1.0 / np.sqrt(deg), 0.0)
    return np.diag((deg > 0).astype(np.float64)) - inv_sqrt[:, None] * a * inv_sqrt[None, :]


def grid_laplacian(h: int, w: int, like: object | None = None):
    """Normalized Laplacian (h*w, h*w) of the 4-neighbour h x w grid, row-major nodes.

    Args:
        h, w: grid size [cells].
        like: pass a torch tensor to get a float64 torch tensor on its device; numpy otherwise.

    Returns:
        (h*w, h*w) float64 array (or tensor). Its spectrum is in [0, 2], and exactly 2 is the
        largest eigenvalue whenever the grid has an edge (the grid graph is bipartite).
    """
    lap = normalized_laplacian(grid_adjacency(h, w))
    if like is not None:
        import torch

        return torch.as_tensor(lap, dtype=torch.float64, device=getattr(like, "device", None))
    return lap
