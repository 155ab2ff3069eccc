"""Torch-side pose helpers. The numpy definitions (used by the runtime too) are in
`runtime.geometry`; these mirror `project_to_so3` for batched tensors inside training/eval.
"""

from __future__ import annotations

import torch

from runtime.geometry import SITE_DEPTH_UNIT, decode_pose, decode_translation, encode_translation  # noqa: F401


def project_to_so3(m: torch.Tensor) -> torch.Tensor:
    """Nearest rotations (SVD, det fixed to +1), differentiable with a stable gradient.

    The runtime's `runtime.geometry.project_to_so3` for batched tensors. Its backward is the
    polar decomposition's (`_SpecialOrthogonalize`), not autograd through `torch.linalg.svd`:
    that one divides by s_i^2 - s_j^2 and turns inf/NaN exactly where a trained network's
    outputs end up, at nearly orthogonal matrices (all singular values ~1).

    Args:
        m: (B, 9) row-major or (B, 3, 3) matrices.

    Returns:
        (B, 3, 3) rotations, same dtype as `m`.
    """
    if m.shape[-1] == 9:
        m = m.reshape(*m.shape[:-1], 3, 3)
    return _SpecialOrthogonalize.apply(m)


class _SpecialOrthogonalize(torch.autograd.Function):
    """R = U diag(1, 1, d) V^T for M = U S V^T, d = sign det(U V^T).

    Backward: write M = R P with P = V S' V^T symmetric, S' = diag(s1, s2, d s3). Then
    dR = R Omega with Omega skew and V^T Omega V = (V^T A V)_ij / (s'_i + s'_j),
    A = R^T dM - dM^T R, so dL/dM = R V W V^T with W_ij = (H_ij - H_ji) / (s'_i + s'_j),
    H = V^T R^T G V. The denominators are sums, not differences, of singular values: finite
    for every M except where the nearest rotation itself is undefined (s'_i + s'_j = 0).
    """

    @staticmethod
    def forward(ctx, m: torch.Tensor) -> torch.Tensor:
        u, s, vh = torch.linalg.svd(m.double())
        d = torch.where(torch.linalg.det(u @ vh) < 0, -1.0, 1.0)
        signs = torch.ones_like(s)
        signs[..., 2] = d
        r = (u * signs.unsqueeze(-2)) @ vh
        ctx.save_for_backward(r, vh, s * signs)
        return r.to(m.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        r, vh, s = ctx.saved_tensors
        v = vh.transpose(-1, -2)
        h = vh @ r.transpose(-1, -2) @ grad.double() @ v
        denom = (s.unsqueeze(-1) + s.unsqueeze(-2)).clamp_min(1e-6)
        w = (h - h.transpose(-1, -2)) / denom
        return (r @ v @ w @ vh).to(grad.dtype)


def decode_translation_torch(code: torch.Tensor, K: torch.Tensor, box: torch.Tensor,
                             mode: str = "site") -> torch.Tensor:
    """Differentiable `runtime.geometry.decode_translation` for batched tensors.

    Args:
        code: (B, 3) translation codes (SITE: unitless; "absolute": metres).
        K: (B, 3, 3) camera matrices [px].
        box: (B, 3) square crop boxes (cx, cy, size) [px].

    Returns:
        (B, 3) translations [m].
    """
    if mode == "absolute":
        return code
    if mode != "site":
        raise ValueError(f"unknown translation mode {mode!r}")
    size = box[:, 2]
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
    u = box[:, 0] + code[:, 0] * size
    v = box[:, 1] + code[:, 1] * size
    z = code[:, 2] * f * SITE_DEPTH_UNIT / size
    x = (u - K[:, 0, 2]) * z / K[:, 0, 0]
    y = (v - K[:, 1, 2]) * z / K[:, 1, 1]
    return torch.stack([x, y, z], dim=1)
