"""The EfficientNet-Lite0 port: the installed ImageNet weights load key for key and classify real
photos; the stride-16 cut, freezing, and bad weight files."""

import cv2
import numpy as np
import pytest
import torch

from poselectr.models.efficientnet import EfficientNetLite, default_weights_path, load_lite0_weights
from runtime.errors import PoselectrError

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
# ImageNet classes: 281-285 domestic cats; 967 espresso, 968 cup; 657 missile, 744 projectile.
PHOTOS = {"chelsea": {281, 282, 283, 284, 285}, "coffee": {967, 968}, "rocket": {657, 744}}


@pytest.fixture(scope="module")
def classifier():
    net = EfficientNetLite(blocks=16, classifier=True)
    assert load_lite0_weights(net) == []  # every key of the file is used
    return net.eval()


@pytest.mark.parametrize("name", sorted(PHOTOS))
def test_imagenet_weights_classify_real_photos(classifier, name):
    skimage_data = pytest.importorskip("skimage.data")  # the dev extra installs scikit-image
    img = cv2.resize(getattr(skimage_data, name)(), (224, 224), interpolation=cv2.INTER_AREA) / 255.0
    x = torch.tensor(((img - MEAN) / STD).transpose(2, 0, 1)[None], dtype=torch.float32)
    with torch.no_grad():
        top = classifier(x)[0].topk(2).indices.tolist()
    assert top[0] in PHOTOS[name] and top[1] in PHOTOS[name], top


def test_wrong_padding_breaks_the_port(classifier):
    # The static TF-'SAME' pad is what the weights expect: symmetric padding moves the logits.
    skimage_data = pytest.importorskip("skimage.data")
    img = cv2.resize(skimage_data.chelsea(), (224, 224), interpolation=cv2.INTER_AREA) / 255.0
    x = torch.tensor(((img - MEAN) / STD).transpose(2, 0, 1)[None], dtype=torch.float32)
    with torch.no_grad():
        ref = classifier(x)
        pad, classifier._stem_pad = classifier._stem_pad, torch.nn.ZeroPad2d(1)
        classifier._conv_stem.padding = (0, 0)
        try:
            moved = classifier(x)
        finally:
            classifier._stem_pad = pad
    assert moved.shape != ref.shape or (moved - ref).abs().max() > 0.1


def test_stride16_cut_shape_and_keys():
    net = EfficientNetLite()
    assert net.out_channels == 112 and net.stride == 16
    assert net(torch.zeros(2, 3, 128, 128)).shape == (2, 112, 8, 8)
    unused = load_lite0_weights(net)
    assert unused and all(k.startswith(("_blocks.1", "_conv_head", "_bn1", "_fc")) for k in unused)
    assert not any(k.startswith("_blocks.10.") for k in unused)


def test_freeze_stops_gradients_and_keeps_batchnorm_statistics():
    net = EfficientNetLite()
    net.freeze(5)
    net.train()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    net(torch.randn(4, 3, 64, 64)).square().mean().backward()
    after = net.state_dict()
    frozen = ("_conv_stem", "_bn0", *(f"_blocks.{i}." for i in range(5)))
    for k in before:
        if k.startswith(frozen):
            assert torch.equal(before[k], after[k]), k  # running stats untouched
    assert all(p.grad is None for n, p in net.named_parameters() if n.startswith(frozen))
    assert net._blocks[5]._depthwise_conv.weight.grad is not None
    assert not torch.equal(before["_blocks.5._bn1.running_mean"], after["_blocks.5._bn1.running_mean"])


def _pretrained_frozen(blocks: int = 5) -> EfficientNetLite:
    net = EfficientNetLite()
    load_lite0_weights(net)
    net.freeze(blocks)
    return net.train().to(memory_format=torch.channels_last)


def test_folded_frozen_prefix_computes_what_the_batchnorms_do():
    """Training runs the frozen stem and blocks with their BatchNorms folded into the convs:
    the same features and the same gradients for the trainable blocks, no new state-dict keys
    or parameters."""
    net = _pretrained_frozen()
    keys = list(net.state_dict())
    x = torch.randn(4, 3, 128, 128).contiguous(memory_format=torch.channels_last)
    outs, grads = [], []
    for fold in (False, True):
        net.fold_frozen = fold
        net.zero_grad()
        y = net(x)
        y.square().mean().backward()
        assert (net._folded[1] is not None) == fold  # the folded path is the one taken
        outs.append(y.detach())
        grads.append(net._blocks[5]._depthwise_conv.weight.grad.clone())
    assert (outs[0] - outs[1]).abs().max() < 1e-4 * outs[0].abs().max()
    assert (grads[0] - grads[1]).abs().max() < 1e-3 * grads[0].abs().max()
    assert list(net.state_dict()) == keys
    assert sum(p.numel() for p in net.parameters()) == sum(
        p.numel() for p in EfficientNetLite().parameters())


def test_folded_prefix_follows_new_weights():
    """Loading other weights after freezing (a resume does) rebuilds the folded prefix."""
    net = _pretrained_frozen()
    x = torch.randn(2, 3, 64, 64).contiguous(memory_format=torch.channels_last)
    net.eval()
    net(x)  # builds the folded prefix from the pretrained weights
    other = {k: (v + 0.05 * torch.randn_like(v)) if v.is_floating_point() and "running_var" not in k
             else v for k, v in net.state_dict().items()}
    net.load_state_dict(other)
    folded = net(x)
    net.fold_frozen = False
    plain = net(x)
    assert (folded - plain).abs().max() < 1e-4 * plain.abs().max()


def test_bad_weight_files_are_named(tmp_path):
    net = EfficientNetLite()
    with pytest.raises(PoselectrError, match="do not exist"):
        load_lite0_weights(net, tmp_path / "nope.pth")
    other = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, other)
    with pytest.raises(PoselectrError, match="not an EfficientNet-Lite0 state dict"):
        load_lite0_weights(net, other)
    assert default_weights_path() is not None  # the train extra ships the wheel
