"""Torch-side pose helpers. The numpy definitions (used by the runtime too) are in
`runtime.geometry`; these mirror `project_to_so3` for batched tensors inside training/eval.
"""

from __future__ import annotations

import torch

from runtime.geometry import SITE_DEPTH_UNIT, decode_pose, decode_translation, encode_translation  # noqa: F401


def project_to_so3(m: torch.Tensor) -> torch.Tensor:
    """Nearest rotations (SVD, det fixed to +1).

    Args:
        m: (B, 9) row-major or (B, 3, 3) matrices.

    Returns:
        (B, 3, 3) rotations, same dtype as `m`.
    """
    if m.shape[-1] == 9:
        m = m.reshape(*m.shape[:-1], 3, 3)
    u, _, vh = torch.linalg.svd(m.double())
    det = torch.linalg.det(u @ vh)
    d = torch.ones(*m.shape[:-2], 3, dtype=torch.float64, device=m.device)
    d[..., 2] = torch.where(det < 0, -1.0, 1.0)
    return ((u * d.unsqueeze(-2)) @ vh).to(m.dtype)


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
