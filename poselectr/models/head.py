"""Pose decoder: graph-node features -> the 12-vector, one output set per object.

The flattened node features keep where on the grid each feature sits, which the translation
offset and the rotation both need (global pooling would throw it away). Object-aware outputs,
as GDR-Net's class-aware heads: the head predicts 12 numbers for every object and the object id
that comes with the box selects one (a GatherElements in ONNX).
"""

from __future__ import annotations

import torch
from torch import nn

from runtime.errors import PoselectrError

# the state-dict key of the one layer that depends on the node grid (it reads the flattened nodes)
NODE_WEIGHT_KEY = "head.mlp.0.weight"
GEOMETRY_PREFIX = "head.geometry."  # state-dict keys of the crop-geometry input
# `runtime.geometry.crop_geometry` is of order 0.1-0.5 in LINEMOD-like frames; this brings it to
# order 1, so that its zero-initialised weights move at the pace of the rest under Adam
GEOMETRY_SCALE = 4.0


class PoseHead(nn.Module):
    """(B, N, D) node features + (B,) object indices [+ (B, 3) crop geometry] -> (B, 12) pose outputs.

    Args:
        num_nodes: N; dim: D; hidden: MLP width; num_objects: objects with their own outputs.
        crop_geometry: also read `runtime.geometry.crop_geometry` (the crop's ray and scale),
            added to the first layer's pre-activation through weights that start at zero, so a
            head grown from one without it (`--init`) starts as exactly that head.
    """

    def __init__(self, *, num_nodes: int, dim: int, hidden: int, num_objects: int,
                 crop_geometry: bool = False) -> None:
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
        self.geometry: nn.Linear | None = None
        if crop_geometry:
            self.geometry = nn.Linear(3, hidden, bias=False)
            nn.init.zeros_(self.geometry.weight)

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor,
                geometry: torch.Tensor | None = None) -> torch.Tensor:
        b = x.shape[0]
        h = self.mlp[0](self.norm(x).reshape(b, -1))
        if self.geometry is not None:
            if geometry is None:
                raise PoselectrError("this model reads the crop's geometry (ModelConfig.crop_geometry): "
                                     "pass runtime.geometry.crop_geometry(K, box) for each crop")
            h = h + self.geometry(geometry.to(h.dtype).reshape(b, 3) * GEOMETRY_SCALE)
        y = self.out(self.mlp[1:](h)).reshape(b, self.num_objects, 12)
        idx = obj_index.reshape(b, 1, 1).expand(b, 1, 12)
        return torch.gather(y, 1, idx).reshape(b, 12)


def _cell_overlap(old: int, new: int) -> torch.Tensor:
    """(new, old): the length of old cell i (unit width) under new cell j, on the same image
    extent cut into `old` and into `new` equal cells. Each column sums to 1."""
    edges = torch.arange(new + 1, dtype=torch.float64) * (old / new)
    left = torch.arange(old, dtype=torch.float64)
    lo = torch.maximum(edges[:-1, None], left[None, :])
    hi = torch.minimum(edges[1:, None], left[None, :] + 1)
    return (hi - lo).clamp(min=0)


def resample_node_weights(weight: torch.Tensor, old_side: int, new_side: int) -> torch.Tensor:
    """(H, old_side**2 * D) weights of a Linear over flattened (row-major) node features ->
    (H, new_side**2 * D) for the same image seen as a `new_side`-wide node grid.

    Each weight is spread over the image area its node covers and gathered back per new node
    (area-weighted, so a weight stays where on the crop it was). The sum of the weights over the
    nodes is kept exactly: a feature constant over the grid gives the same pre-activation, so a
    head grown to a larger input (`--input-size` with `--init`) starts near the old head rather
    than from scratch.
    """
    hidden, flat = weight.shape
    dim, rest = divmod(flat, old_side * old_side)
    if rest:
        raise ValueError(f"weight of width {flat} is not {old_side}x{old_side} nodes x D")
    m = _cell_overlap(old_side, new_side).to(weight.dtype)
    grid = weight.reshape(hidden, old_side, old_side, dim)
    out = torch.einsum("ja,kb,habd->hjkd", m, m, grid)
    return out.reshape(hidden, new_side * new_side * dim).contiguous()
