"""ResNet-18/34/50 backbones with torchvision's module names, so its ImageNet weights load.

The design card leaves torchvision out (it does not import beside every torch build), so the
network is written here; the state-dict keys and shapes follow torchvision exactly (a golden list
in tests/poselectr/models/ pins them). Two ways to reach output stride 16: stop after layer3
(`stages=3`, the edge choice: a quarter of ResNet-18's parameters and MACs), or keep layer4 and
trade its stride for dilation 2 (`stages=4`, DeepLab-style, the paper choice).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from runtime.errors import PoselectrError

SPECS: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
}


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, dilation: int = 1,
                 downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, dilation: int = 1,
                 downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        # Stride on the 3x3 conv (torchvision's "ResNet v1.5").
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, padding=dilation, dilation=dilation,
                               bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


class ResNet(nn.Module):
    """ResNet feature extractor: (B, 3, H, W) -> (B, out_channels, H/os, W/os).

    Args:
        name: "resnet18", "resnet34" or "resnet50".
        stages: 3 (stop after layer3, stride 16) or 4.
        output_stride: 16 or 32; 16 with 4 stages dilates layer4.
        num_classes: add torchvision's `fc` classifier (only to compare parameter counts).
    """

    def __init__(self, name: str = "resnet18", *, stages: int = 4, output_stride: int = 32,
                 num_classes: int = 0) -> None:
        super().__init__()
        if name not in SPECS:
            raise PoselectrError(f"unknown backbone {name!r}; choose one of {', '.join(SPECS)}")
        if stages not in (3, 4):
            raise PoselectrError(f"backbone stages must be 3 or 4, got {stages}")
        natural = 16 if stages == 3 else 32
        if output_stride not in (16, 32) or output_stride > natural:
            raise PoselectrError(
                f"output stride {output_stride} is not reachable with {stages} stages; use "
                f"{'16' if stages == 3 else '16 or 32'}"
            )
        kind, layers = SPECS[name]
        block = BasicBlock if kind == "basic" else Bottleneck
        self.name = name
        self.inplanes = 64
        self.dilation = 1
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], stride=2)
        self.layer3 = self._make_layer(block, 256, layers[2], stride=2)
        self.stages = stages
        self.out_channels = 256 * block.expansion
        if stages == 4:
            dilate = output_stride == 16
            self.layer4 = self._make_layer(block, 512, layers[3], stride=2, dilate=dilate)
            self.out_channels = 512 * block.expansion
        self.fc = nn.Linear(self.out_channels, num_classes) if num_classes else None
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        # Zero-init the last BN of each residual branch: every block starts as the identity,
        # which trains noticeably faster from scratch (Goyal et al. 2017).
        for m in self.modules():
            if isinstance(m, Bottleneck):
                nn.init.zeros_(m.bn3.weight)
            elif isinstance(m, BasicBlock):
                nn.init.zeros_(m.bn2.weight)

    def _make_layer(self, block: type, planes: int, blocks: int, stride: int = 1,
                    dilate: bool = False) -> nn.Sequential:
        previous_dilation = self.dilation
        if dilate:
            self.dilation *= stride
            stride = 1
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, previous_dilation, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes, dilation=self.dilation) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer3(self.layer2(self.layer1(x)))
        if self.stages == 4:
            x = self.layer4(x)
        if self.fc is not None:
            return self.fc(torch.flatten(nn.functional.adaptive_avg_pool2d(x, 1), 1))
        return x


def load_torchvision_weights(backbone: ResNet, path: str | Path) -> None:
    """Load a torchvision ImageNet state dict (e.g. resnet18-f37072fd.pth) into `backbone`.

    Keys are checked strictly: the classifier `fc.*` (and `layer4.*` for a 3-stage backbone) are
    the only keys allowed to be left over; anything else missing or unexpected is an error that
    names the keys. Loaded with `weights_only=True`: never unpickles code.
    """
    path = Path(path)
    if not path.is_file():
        raise PoselectrError(f"backbone weights file {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for non-checkpoint files
        raise PoselectrError(f"{path} is not a torch state dict ({type(e).__name__}: {e})") from None
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    ignorable = ("fc.",) if backbone.stages == 4 else ("fc.", "layer4.")
    state = {k: v for k, v in state.items() if not k.startswith(ignorable)}
    own = backbone.state_dict()
    own = {k: v for k, v in own.items() if not k.startswith("fc.")}
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        def show(keys: list[str]) -> str:
            return ", ".join(keys[:6]) + (f" (+{len(keys) - 6} more)" if len(keys) > 6 else "")

        parts = []
        if missing:
            parts.append(f"missing keys: {show(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {show(unexpected)}")
        if wrong:
            parts.append(f"shape mismatch: {show(wrong)}")
        raise PoselectrError(
            f"{path} does not match torchvision's {backbone.name} layout ({'; '.join(parts)}); "
            f"pass the ImageNet weights of {backbone.name} itself"
        )
    backbone.load_state_dict(state, strict=False)
