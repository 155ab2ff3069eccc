"""Training-only dense head: per-cell model coordinates and visibility from the backbone's grid.

A pose regressed from one flattened vector gets one error signal per crop, however many pixels
the object covers. This head asks every cell of the feature grid which point of the object it
sees (its model coordinates, as GDR-Net's and CDPN's dense correspondences do, at cell rather
than pixel resolution) and whether it sees the object at all. For an object that only its paint
orients (a near-symmetric shape), that is a question a cell can only answer by reading the paint
where it is, a signal the pose loss alone gave weakly (the shipped edge model's ring and dumbbell
at ~90 deg median rotation error). The head is attached by the trainer
(`TrainConfig.coord_weight` > 0), dropped from deployable checkpoints, and never exported: the
deployed network is the same as without it.
"""

from __future__ import annotations

import torch
from torch import nn

PREFIX = "coord_head."  # its keys in a model state dict


class CoordinateHead(nn.Module):
    """(B, D, h, w) projected backbone grid + (B,) object indices -> (B, 4, 2h, 2w).

    Channels 0-2: model coordinates divided by the object's diameter (unitless); channel 3: the
    logit of the fraction of the cell the object covers, visible. Object-aware outputs as the
    pose head's: every object has its own 4 channels and the object index selects them.

    Args:
        dim: D; num_objects: objects with their own outputs; hidden: width of the upsampling
            path (kept small: the head costs ~5% of a training step at 128 px).
    """

    def __init__(self, dim: int, num_objects: int, hidden: int = 64) -> None:
        super().__init__()
        self.num_objects = num_objects
        self.reduce = nn.Sequential(nn.Conv2d(dim, hidden, 1), nn.ReLU(inplace=True))
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.refine = nn.Sequential(nn.Conv2d(hidden, hidden // 2, 3, padding=1), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(hidden // 2, 4 * num_objects, 1)

    def forward(self, grid: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        y = self.out(self.refine(self.up(self.reduce(grid))))  # (B, 4 O, 2h, 2w)
        b, _, h, w = y.shape
        y = y.reshape(b, self.num_objects, 4, h, w)
        idx = obj_index.reshape(b, 1, 1, 1, 1).expand(b, 1, 4, h, w)
        return torch.gather(y, 1, idx).reshape(b, 4, h, w)


def without_coordinate_head(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A model state dict without the training-only head's tensors."""
    return {k: v for k, v in state.items() if not k.startswith(PREFIX)}
