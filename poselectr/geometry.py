"""Torch-side pose helpers. The numpy definitions (used by the runtime too) are in
`runtime.geometry`; these mirror `project_to_so3` for batched tensors inside training/eval.
"""

from __future__ import annotations

import torch

from runtime.geometry import decode_pose, decode_translation, encode_translation  # noqa: F401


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
