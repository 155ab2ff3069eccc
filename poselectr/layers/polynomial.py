"""Orthogonal polynomial bases of a graph Laplacian: Legendre (the paper) and Chebyshev (ablation).

For a normalized Laplacian L (spectrum in [0, 2]) the rescaled operator L~ = L - I has its
spectrum in [-1, 1], where both families are orthogonal. On a fixed grid the matrices P_k(L~) are
constants, computed once in float64 here and stored as buffers (ONNX initializers).
"""

from __future__ import annotations

import numpy as np


def rescale_laplacian(lap, lambda_max: float = 2.0):
    """L~ = 2 L / lambda_max - I; lambda_max = 2 is exact for a bipartite graph (any grid)."""
    n = lap.shape[-1]
    eye = np.eye(n) if isinstance(lap, np.ndarray) else _torch_eye_like(lap)
    return (2.0 / lambda_max) * lap - eye


def legendre_basis(lap, order: int, lambda_max: float = 2.0):
    """Legendre polynomials P_0..P_K of the rescaled Laplacian.

    Recurrence: P_0 = I, P_1 = x, (n + 1) P_{n+1} = (2n + 1) x P_n - n P_{n-1}.

    Args:
        lap: (N, N) normalized Laplacian, numpy or torch.
        order: K >= 0.

    Returns:
        (K+1, N, N) stack, same library and dtype as `lap`.
    """
    x = rescale_laplacian(lap, lambda_max)
    return _recurrence(x, order, lambda n, p, q: ((2 * n + 1) * (x @ p) - n * q) / (n + 1))


def chebyshev_basis(lap, order: int, lambda_max: float = 2.0):
    """Chebyshev polynomials T_0..T_K of the rescaled Laplacian (T_{n+1} = 2 x T_n - T_{n-1}).

    Args:
        lap: (N, N) normalized Laplacian, numpy or torch.
        order: K >= 0.

    Returns:
        (K+1, N, N) stack, same library and dtype as `lap`.
    """
    x = rescale_laplacian(lap, lambda_max)
    return _recurrence(x, order, lambda n, p, q: 2 * (x @ p) - q)


BASES = {"legendre": legendre_basis, "chebyshev": chebyshev_basis}


def _recurrence(x, order: int, step):
    if order < 0:
        raise ValueError(f"polynomial order must be >= 0, got {order}")
    n = x.shape[-1]
    eye = np.eye(n) if isinstance(x, np.ndarray) else _torch_eye_like(x)
    terms = [eye, x][: order + 1]
    for k in range(1, order):
        terms.append(step(k, terms[k], terms[k - 1]))
    if isinstance(x, np.ndarray):
        return np.stack(terms)
    import torch

    return torch.stack(terms)


def _torch_eye_like(t):
    import torch

    return torch.eye(t.shape[-1], dtype=t.dtype, device=t.device)
