"""PoseLecTr: backbone -> projection + 2D positions -> attention blocks with distilling ->
Legendre (or Chebyshev) graph block -> pose head. `build_model` maps a ModelConfig onto layers.
"""

from __future__ import annotations

import torch
from torch import nn

from poselectr.config import ModelConfig
from poselectr.layers import AttentionBlock, DistillingLayer, PolynomialGraphConv
from poselectr.layers.positional import sincos_2d
from poselectr.models.efficientnet import LITE0_STRIDE8_BLOCKS, LITE0_STRIDE16_BLOCKS, EfficientNetLite
from poselectr.models.head import PoseHead
from poselectr.models.resnet import ResNet
from runtime.errors import PoselectrError

FINE_PREFIX = "fine_proj."  # state-dict keys of the fine-features branch


class PoseLecTr(nn.Module):
    """(B, 3, S, S) normalized RGB crops + (B,) object indices -> (B, 12) pose outputs.

    The 12 outputs are 9 rotation entries (row-major, projected to SO(3) after the network) and
    3 translation codes (see runtime.geometry for the modes).
    """

    def __init__(
        self, *, backbone: nn.Module, dim: int, grid: int, stages: nn.ModuleList,
        graph: nn.ModuleList, head: PoseHead, input_size: int, fine_features: bool = False,
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.proj = nn.Sequential(
            nn.Conv2d(backbone.out_channels, dim, 1, bias=False), nn.BatchNorm2d(dim)
        )
        # `fine_features`: the stride-8 map (B, C8, 2h, 2w), each 2x2 block of cells stacked into
        # one cell (space to depth), projected and added to the token grid. Zero at the start,
        # so a model trained without it (`--init`) starts as exactly that model.
        self.fine_proj: nn.Conv2d | None = None
        if fine_features:
            self.fine_proj = nn.Conv2d(4 * backbone.channels_after(LITE0_STRIDE8_BLOCKS), dim, 1, bias=False)
            nn.init.zeros_(self.fine_proj.weight)
        self.register_buffer("pos", sincos_2d(grid, grid, dim), persistent=False)
        self.stages = stages
        self.graph = graph
        self.head = head
        self.input_size = input_size
        # training-only (`poselectr.models.coord_head`): attached by the trainer, never exported
        self.coord_head: nn.Module | None = None

    def forward(self, image: torch.Tensor, obj_index: torch.Tensor, geometry: torch.Tensor | None = None,
                with_coords: bool = False):
        """(B, 12) pose outputs; with `with_coords` (training, with a coordinate head attached)
        also the head's (B, 4, 2h, 2w) dense outputs, from the same forward pass.

        `geometry`: (B, 3) `runtime.geometry.crop_geometry` of each crop; required by a model built
        with `crop_geometry`, ignored by one without."""
        grid = self.grid(image)
        pose = self.head(self.nodes(grid), obj_index, geometry)
        if not with_coords:
            return pose
        if self.coord_head is None:
            raise PoselectrError("with_coords needs a coordinate head (TrainConfig.coord_weight > 0)")
        return pose, self.coord_head(grid, obj_index)

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) crops -> (B, N, D) graph-node features, what the head reads."""
        return self.nodes(self.grid(image))

    def grid(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) crops -> (B, D, S/16, S/16) projected backbone features (with
        `fine_proj`, plus the projected stride-8 features)."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise PoselectrError(f"expected images (B, 3, H, W), got shape {tuple(image.shape)}")
        if image.shape[-2:] != (self.input_size, self.input_size):
            raise PoselectrError(
                f"expected {self.input_size}x{self.input_size} crops, got "
                f"{image.shape[-2]}x{image.shape[-1]}; resize to the preset's input size"
            )
        if self.fine_proj is None:
            return self.proj(self.backbone(image))
        coarse, fine = self.backbone(image, tap=LITE0_STRIDE8_BLOCKS)
        return self.proj(coarse) + self.fine_proj(nn.functional.pixel_unshuffle(fine, 2))

    def nodes(self, x: torch.Tensor) -> torch.Tensor:
        """(B, D, h, w) projected grid -> (B, N, D) graph-node features (attention, distilling,
        graph block)."""
        b, d, h, w = x.shape
        x = x.flatten(2).transpose(1, 2) + self.pos  # (B, N, D)
        for stage in self.stages:
            if isinstance(stage, DistillingLayer):
                x = stage(x.transpose(1, 2).reshape(b, d, h, w))
                h, w = x.shape[-2:]
                x = x.flatten(2).transpose(1, 2)
            else:
                x = stage(x)
        for layer in self.graph:
            x = layer(x)
        return x


def build_model(cfg: ModelConfig) -> PoseLecTr:
    """The one place a config becomes layers."""
    if cfg.backbone == "efficientnet_lite0":
        backbone: nn.Module = EfficientNetLite(blocks=LITE0_STRIDE16_BLOCKS)
    else:
        backbone = ResNet(cfg.backbone, stages=cfg.backbone_stages, output_stride=cfg.output_stride)
    side = cfg.grid_size(before_distill=True)
    stages: list[nn.Module] = []
    distills_left = cfg.distill_steps if cfg.distill else 0
    for i in range(cfg.attention_blocks):
        if cfg.attention:
            stages.append(AttentionBlock(dim=cfg.dim, heads=cfg.heads, ffn_ratio=cfg.ffn_ratio,
                                         normalizer=cfg.normalizer))
        if distills_left and i < cfg.attention_blocks - 1:
            stages.append(DistillingLayer(dim=cfg.dim))
            side = (side + 1) // 2
            distills_left -= 1
    assert side == cfg.grid_size(), (side, cfg.grid_size())
    graph = [
        PolynomialGraphConv(dim=cfg.dim, grid=(side, side), order=cfg.graph_order,
                            basis=cfg.graph_basis)
        for _ in range(cfg.graph_layers)
    ]
    head = PoseHead(num_nodes=side * side, dim=cfg.dim, hidden=cfg.head_hidden,
                    num_objects=cfg.num_objects, crop_geometry=cfg.crop_geometry)
    return PoseLecTr(backbone=backbone, dim=cfg.dim, grid=cfg.grid_size(before_distill=True),
                     stages=nn.ModuleList(stages), graph=nn.ModuleList(graph), head=head,
                     input_size=cfg.input_size, fine_features=cfg.fine_features)
