"""Pose decoder: graph-node features -> the 12-vector, one output set per object.

The flattened node features keep where on the grid each feature sits, which the translation
offset and the rotation both need (global pooling would throw it away). Object-aware outputs,
as GDR-Net's class-aware heads: the head predicts 12 numbers for every object and the object id
that comes with the box selects one (a GatherElements in ONNX).
"""

from __future__ import annotations

import torch
from torch import nn


class PoseHead(nn.Module):
    """(B, N, D) node features + (B,) object indices -> (B, 12) pose outputs.

    Args:
        num_nodes: N; dim: D; hidden: MLP width; num_objects: objects with their own outputs.
    """

    def __init__(self, *, num_nodes: int, dim: int, hidden: int, num_objects: int) -> None:
        super().__init__()
        self.num_objects = num_objects
        self.norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(num_nodes * dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU()
        )
        self.out = nn.Linear(hidden, 12 * num_objects)
        # Start at the identity rotation and a plausible SITE code (centred, ~1 depth unit), so
        # the first steps learn corrections rather than the output scale.
        bias = torch.tensor([1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 1.0]).repeat(num_objects)
        with torch.no_grad():
            self.out.bias.copy_(bias)
        nn.init.normal_(self.out.weight, std=1e-3)

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        y = self.out(self.mlp(self.norm(x).reshape(b, -1))).reshape(b, self.num_objects, 12)
        idx = obj_index.reshape(b, 1, 1).expand(b, 1, 12)
        return torch.gather(y, 1, idx).reshape(b, 12)
