"""The paper's pose loss: eta1 * mean ||R_hat - R||_F^2 + eta2 * mean ||t_hat - t||^2."""

from __future__ import annotations

import torch


def pose_loss(
    pred: torch.Tensor, target: torch.Tensor, eta_rotation: float = 1.0,
    eta_translation: float = 1.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Loss on the raw 12-vectors.

    Args:
        pred: (B, 12) network outputs (9 rotation entries row-major, 3 translation codes).
        target: (B, 12) ground truth in the same encoding (translation codes per the model's
            translation mode: unitless SITE codes, or metres in "absolute" mode).
        eta_rotation, eta_translation: the paper's eta1 and eta2.

    Returns:
        The scalar loss and its two terms (detached) for logging.
    """
    pred = pred.float()
    rot = (pred[:, :9] - target[:, :9]).pow(2).sum(dim=1).mean()
    trans = (pred[:, 9:] - target[:, 9:]).pow(2).sum(dim=1).mean()
    loss = eta_rotation * rot + eta_translation * trans
    return loss, {"loss_rot": rot.detach(), "loss_trans": trans.detach()}
