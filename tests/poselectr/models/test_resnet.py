"""The backbone follows torchvision's state-dict scheme, so its ImageNet weights load."""

import json
from pathlib import Path

import pytest
import torch

from poselectr.models.resnet import ResNet, load_torchvision_weights
from runtime.errors import PoselectrError

GOLDEN = json.loads((Path(__file__).parent / "torchvision_resnet_keys.json").read_text())
# torchvision.models.resnetXX(num_classes=1000) parameter counts, from its documentation.
TORCHVISION_PARAMS = {"resnet18": 11_689_512, "resnet34": 21_797_672, "resnet50": 25_557_032}


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_state_dict_keys_and_shapes_match_torchvision(name):
    model = ResNet(name, stages=4, output_stride=32, num_classes=1000)
    got = [[k, list(v.shape)] for k, v in model.state_dict().items()]
    assert got == GOLDEN[name]
    assert sum(p.numel() for p in model.parameters()) == TORCHVISION_PARAMS[name]


@pytest.mark.parametrize("stages,stride,expected", [(3, 16, 8), (4, 32, 4), (4, 16, 8)])
def test_output_stride(stages, stride, expected):
    model = ResNet("resnet18", stages=stages, output_stride=stride).eval()
    assert model(torch.zeros(1, 3, 128, 128)).shape[-1] == expected


def test_loads_torchvision_layout_file(tmp_path):
    full = ResNet("resnet18", stages=4, output_stride=32, num_classes=1000)
    torch.save(full.state_dict(), tmp_path / "resnet18.pth")
    edge = ResNet("resnet18", stages=3, output_stride=16)
    load_torchvision_weights(edge, tmp_path / "resnet18.pth")
    torch.testing.assert_close(edge.conv1.weight, full.conv1.weight)
    torch.testing.assert_close(edge.layer3[1].bn2.running_var, full.layer3[1].bn2.running_var)


def test_wrong_weights_name_the_keys(tmp_path):
    torch.save(ResNet("resnet50", stages=4).state_dict(), tmp_path / "r50.pth")
    with pytest.raises(PoselectrError, match="shape mismatch|unexpected keys"):
        load_torchvision_weights(ResNet("resnet18", stages=4), tmp_path / "r50.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(PoselectrError, match="not a torch state dict"):
        load_torchvision_weights(ResNet("resnet18"), tmp_path / "junk.pth")
    with pytest.raises(PoselectrError, match="does not exist"):
        load_torchvision_weights(ResNet("resnet18"), tmp_path / "missing.pth")
