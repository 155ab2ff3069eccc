import pytest
import torch

from poselectr.config import PRESETS, VARIANTS, ConfigError, make_config
from poselectr.layers import AttentionBlock, DistillingLayer, PolynomialGraphConv
from poselectr.models import build_model
from runtime.errors import PoselectrError


def _small(preset: str, variant: str):
    # Paper-sized widths at a reduced input keep this test quick; the real sizes are exercised
    # by test_paper_preset_full_size below.
    cfg = make_config(preset, variant, num_objects=3)
    if preset == "paper":
        cfg = make_config(preset, variant, num_objects=3, input_size=128, dim=64, heads=4,
                          head_hidden=64)
    return cfg


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_and_variant_runs_forward_and_backward(preset, variant):
    cfg = _small(preset, variant).model
    model = build_model(cfg)
    x = torch.randn(2, 3, cfg.input_size, cfg.input_size)
    out = model(x, torch.tensor([0, 2]))
    assert out.shape == (2, 12)
    out.square().sum().backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)


def test_paper_preset_full_size():
    cfg = make_config("paper").model
    model = build_model(cfg).eval()
    with torch.no_grad():
        assert model(torch.randn(1, 3, 256, 256), torch.zeros(1, dtype=torch.long)).shape == (1, 12)
    assert model.backbone.name == "resnet50" and cfg.grid_size() == 8


def _kinds(model):
    return [type(m) for m in model.modules()]


def test_variant_switches_change_the_graph():
    full = build_model(make_config("edge").model)
    assert AttentionBlock in _kinds(full) and DistillingLayer in _kinds(full)
    no_att = build_model(make_config("edge", "no-attention").model)
    assert AttentionBlock not in _kinds(no_att) and DistillingLayer in _kinds(no_att)
    no_dist = build_model(make_config("edge", "no-distill").model)
    assert DistillingLayer not in _kinds(no_dist)
    assert no_dist.graph[0].num_nodes == 64 and full.graph[0].num_nodes == 16
    cheb = build_model(make_config("edge", "cheb").model)
    assert {g.basis for g in cheb.graph} == {"chebyshev"}
    assert {g.basis for g in full.graph} == {"legendre"}
    soft = build_model(make_config("edge", "softmax").model)
    assert {b.attn.normalizer for b in soft.stages if isinstance(b, AttentionBlock)} == {"softmax"}
    assert all(isinstance(g, PolynomialGraphConv) for g in full.graph)


def test_object_aware_head_selects_per_object_outputs():
    model = build_model(make_config("edge", num_objects=4).model).eval()
    x = torch.randn(1, 3, 128, 128).repeat(4, 1, 1, 1)
    ids = torch.tensor([2, 0, 3, 1])  # not the batch positions: the head must follow the ids
    with torch.no_grad():
        model.head.out.weight.normal_()
        out = model(x, ids)
        alone = torch.cat([model(x[i:i + 1], ids[i:i + 1]) for i in range(4)])
        every = model.head.out(model.head.mlp(model.head.norm(model.features(x[:1])).reshape(1, -1)))
    assert not torch.allclose(out[0], out[1])
    torch.testing.assert_close(out, alone)
    torch.testing.assert_close(out, every.reshape(4, 12)[ids])


def test_bad_inputs_are_named():
    model = build_model(make_config("edge").model)
    with pytest.raises(PoselectrError, match="128x128"):
        model(torch.zeros(1, 3, 96, 96), torch.zeros(1, dtype=torch.long))
    with pytest.raises(PoselectrError, match=r"\(B, 3, H, W\)"):
        model(torch.zeros(1, 1, 128, 128), torch.zeros(1, dtype=torch.long))
    with pytest.raises(ConfigError, match="edge, paper|paper, edge"):
        make_config("tiny")
    with pytest.raises(ConfigError, match="no-attention"):
        make_config("edge", "nope")
    with pytest.raises(ConfigError, match="multiple of output_stride 16"):
        make_config("edge", input_size=150)
    with pytest.raises(ConfigError, match="positive number of pixels"):
        make_config("edge", input_size=-16)


def test_coordinate_head_reads_the_backbone_grid_and_leaves_the_pose_alone():
    from poselectr.models.coord_head import CoordinateHead

    cfg = make_config("edge", num_objects=3).model
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    x, idx = torch.randn(2, 3, 128, 128), torch.tensor([0, 2])
    with pytest.raises(PoselectrError, match="coordinate head"):
        model(x, idx, with_coords=True)
    pose = model(x, idx)
    model.coord_head = CoordinateHead(cfg.dim, cfg.num_objects).eval()
    pose2, dense = model(x, idx, with_coords=True)
    assert dense.shape == (2, 4, 16, 16)
    assert torch.equal(pose, pose2) and torch.equal(pose, model(x, idx))
    # object-aware: object 2's channels, not object 0's
    full = model.coord_head.out(model.coord_head.refine(model.coord_head.up(model.coord_head.reduce(model.grid(x)))))
    assert torch.allclose(dense[1], full[1, 8:12], atol=1e-6)
    # its loss trains the backbone the pose reads
    dense.sum().backward()
    assert model.proj[0].weight.grad.abs().sum() > 0


def test_fine_features_start_as_the_model_without_them_and_then_read_the_stride_8_map():
    from poselectr.models.efficientnet import LITE0_STRIDE8_BLOCKS

    torch.manual_seed(0)
    plain = build_model(make_config("edge", num_objects=3).model).eval()
    fine = build_model(make_config("edge", num_objects=3, fine_features=True).model).eval()
    missing, unexpected = fine.load_state_dict(plain.state_dict(), strict=False)
    assert missing == ["fine_proj.weight"] and not unexpected
    x, idx = torch.randn(2, 3, 128, 128), torch.tensor([0, 2])
    for frozen in (-1, 5):  # whole, and with the folded frozen prefix the trainer runs
        if frozen >= 0:
            plain.backbone.freeze(frozen), fine.backbone.freeze(frozen)
        assert torch.equal(plain.grid(x), fine.grid(x))
    coarse, tapped = fine.backbone(x, tap=LITE0_STRIDE8_BLOCKS)
    assert tapped.shape == (2, 40, 16, 16) and torch.equal(coarse, plain.backbone(x))
    with torch.no_grad():
        fine.fine_proj.weight.normal_(0, 0.1)
    # the branch adds the projected 2x2 cell stacks of the stride-8 map to the grid
    added = fine.fine_proj(torch.nn.functional.pixel_unshuffle(tapped, 2))
    assert torch.allclose(fine.grid(x), plain.grid(x) + added, atol=1e-5)
    assert added.abs().max() > 1e-3
    fine.train()
    fine(x, idx).sum().backward()
    assert fine.fine_proj.weight.grad.abs().sum() > 0
    with pytest.raises(ConfigError, match="fine_features"):
        make_config("edge", backbone="resnet18", fine_features=True)


def test_crop_geometry_starts_as_the_model_without_it_and_then_reads_where_the_crop_sits():
    from poselectr.models.head import GEOMETRY_SCALE
    from runtime.errors import PoselectrError

    torch.manual_seed(0)
    plain = build_model(make_config("edge", num_objects=3).model).eval()
    geo = build_model(make_config("edge", num_objects=3, crop_geometry=True).model).eval()
    missing, unexpected = geo.load_state_dict(plain.state_dict(), strict=False)
    assert missing == ["head.geometry.weight"] and not unexpected
    x, idx = torch.randn(2, 3, 128, 128), torch.tensor([0, 2])
    g = torch.tensor([[-0.4, 0.3, 0.15], [0.2, -0.1, 0.3]])
    with torch.no_grad():
        assert torch.equal(geo(x, idx, g), plain(x, idx))
        assert torch.equal(plain(x, idx, g), plain(x, idx))  # a model without the input ignores it
        with pytest.raises(PoselectrError, match="crop_geometry"):
            geo(x, idx)
        geo.head.geometry.weight.normal_(0, 0.1)
        # the input adds W (g * scale) to the head's first pre-activation, per crop
        nodes = geo.nodes(geo.grid(x))
        h = geo.head.mlp[0](geo.head.norm(nodes).reshape(2, -1)) + (g * GEOMETRY_SCALE) @ geo.head.geometry.weight.T
        y = geo.head.out(geo.head.mlp[1:](h)).reshape(2, 3, 12)
        assert torch.allclose(geo(x, idx, g), y[torch.arange(2), idx], atol=1e-5)
        # the same crop cut at another place of the frame gives another pose
        assert (geo(x, idx, g) - geo(x, idx, g.flip(0))).abs().max() > 1e-3
    geo.train()
    geo(x, idx, g).sum().backward()
    assert geo.head.geometry.weight.grad.abs().sum() > 0
