"""Export mechanics on a tiny random-weight model (the parity suite uses the trained one)."""

import numpy as np
import onnx
import pytest
import torch

from export.onnx_export import export_onnx
from export.quantize import quantize_int8
from poselectr.config import make_config
from poselectr.layers import grid_laplacian, legendre_basis
from poselectr.models import build_model
from runtime.errors import PoselectrError
from runtime.metadata import ModelMetadata, ObjectInfo
from runtime.model_file import read_metadata


def _tiny(variant="full"):
    cfg = make_config("edge", variant, input_size=64, dim=32, heads=2, head_hidden=32,
                      num_objects=2)
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    objects = tuple(ObjectInfo(i + 1, f"obj{i + 1}", 0.1, i == 1, (-0.05,) * 3, (0.1,) * 3)
                    for i in range(2))
    return model, ModelMetadata(input_size=64, objects=objects, preset="edge", variant=variant)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    model, meta = _tiny()
    path = tmp_path_factory.mktemp("exp") / "m.onnx"
    info = export_onnx(model, meta, path)
    return model, meta, path, info


def test_export_writes_pinned_opset_metadata_and_matches_torch(exported):
    model, meta, path, info = exported
    proto = onnx.load(str(path))
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [17]
    assert read_metadata(path) == meta
    assert info.max_abs_diff_vs_torch < 1e-4
    assert info.nodes_after_simplify < info.nodes_before_simplify


def test_polynomials_are_constant_initializers_and_sparsemax_is_standard_ops(exported):
    model, meta, path, info = exported
    proto = onnx.load(str(path))
    ops = {n.op_type for n in proto.graph.node}
    assert "TopK" not in ops and "ReduceMax" in ops  # the sort-free fixed point by default
    assert info.sparsemax_form == "fixed-point"
    assert set(info.sparsemax_steps) == {"stages.0.attn", "stages.2.attn"}
    assert all(k >= 1 for k in info.sparsemax_steps.values())
    assert all(n.domain in ("", "ai.onnx") for n in proto.graph.node)
    expected = legendre_basis(grid_laplacian(2, 2), 3).reshape(-1, 4)
    inits = [onnx.numpy_helper.to_array(i) for i in proto.graph.initializer]
    assert any(a.shape == expected.shape and np.allclose(a, expected, atol=1e-6) for a in inits)


def test_dynamic_batch(exported):
    import onnxruntime as ort

    model, meta, path, _ = exported
    sess = ort.InferenceSession(str(path))
    x = np.random.default_rng(0).normal(size=(3, 3, 64, 64)).astype(np.float32)
    idx = np.array([0, 1, 1])
    out = sess.run(None, {"image": x, "obj_index": idx})[0]
    with torch.no_grad():
        ref = model(torch.from_numpy(x), torch.from_numpy(idx)).numpy()
    np.testing.assert_allclose(out, ref, atol=1e-4)


def test_bad_opset_is_named(tmp_path):
    model, meta = _tiny()
    with pytest.raises(PoselectrError, match="opset 9"):
        export_onnx(model, meta, tmp_path / "m.onnx", opset=9)
    assert not (tmp_path / "m.onnx").exists()


def test_interrupted_write_leaves_no_partial_model(tmp_path, monkeypatch):
    model, meta = _tiny()
    import runtime.model_file as ck

    def power_cut(fd):  # the bytes are in the temporary file, not yet on disk under its name
        raise KeyboardInterrupt

    monkeypatch.setattr(ck.os, "fsync", power_cut)
    with pytest.raises(KeyboardInterrupt):
        export_onnx(model, meta, tmp_path / "m.onnx")
    assert list(tmp_path.iterdir()) == []


def test_int8_quantizes_convs_keeps_head_output_float_and_checks_calibration(exported, tmp_path):
    model, meta, path, _ = exported
    rng = np.random.default_rng(0)
    imgs = rng.normal(size=(8, 3, 64, 64)).astype(np.float32)
    res = quantize_int8(path, tmp_path / "m.int8.onnx", imgs, np.zeros(8, np.int64))
    proto = onnx.load(str(res.path))
    q_inputs = {i for n in proto.graph.node if n.op_type == "DequantizeLinear" for i in n.output}
    out = [n for n in proto.graph.node if n.name.startswith("/head/out/") and n.op_type == "Gemm"]
    assert out and not any(set(n.input) & q_inputs for n in out)
    mlp = [n for n in proto.graph.node if n.name.startswith("/head/mlp") and n.op_type == "Gemm"]
    assert mlp and all(set(n.input) & q_inputs for n in mlp)
    convs = [n for n in proto.graph.node if n.op_type == "Conv"]
    assert convs and all(set(n.input) & q_inputs for n in convs)
    assert read_metadata(res.path).precision == "int8"
    assert "image" not in _activation_scales(res.path)  # the stem reads it in float (float boundaries)
    # The calibration crops set the ranges (MinMax): the network input's scale, where the
    # quantizer's graph keeps it, is their span.
    full = quantize_int8(path, tmp_path / "q.onnx", imgs, np.zeros(8, np.int64), "minmax",
                         float_boundaries=False)
    scale = _activation_scales(full.path)["image"]
    assert scale == pytest.approx((imgs.max() - min(imgs.min(), 0.0)) / 255.0, rel=1e-3)
    other = quantize_int8(path, tmp_path / "x4.onnx", imgs * 4, np.zeros(8, np.int64), "minmax",
                          float_boundaries=False)
    assert _activation_scales(other.path)["image"] == pytest.approx(4 * scale, rel=1e-3)
    with pytest.raises(PoselectrError, match="empty"):
        quantize_int8(path, tmp_path / "x.onnx", imgs[:0], np.zeros(0, np.int64))
    with pytest.raises(PoselectrError, match="rebuild the calibration set"):
        quantize_int8(path, tmp_path / "x.onnx", imgs[:, :, :32, :32], np.zeros(8, np.int64))


def test_sort_form_still_exports_and_both_forms_agree(exported, tmp_path):
    import onnxruntime as ort

    model, meta, path, _ = exported
    info = export_onnx(model, meta, tmp_path / "sort.onnx", sparsemax="sort")
    assert info.sparsemax_form == "sort" and info.sparsemax_steps == {}
    assert "TopK" in {n.op_type for n in onnx.load(str(tmp_path / "sort.onnx")).graph.node}
    x = np.random.default_rng(1).normal(size=(4, 3, 64, 64)).astype(np.float32) * 2
    feed = {"image": x, "obj_index": np.array([0, 1, 0, 1])}
    a = ort.InferenceSession(str(path)).run(None, feed)[0]
    b = ort.InferenceSession(str(tmp_path / "sort.onnx")).run(None, feed)[0]
    np.testing.assert_allclose(a, b, atol=1e-4)
    # the switch is a trace-time one: the model itself is left in its exact sort form
    assert all(m.fixed_point_steps is None for m in model.modules() if hasattr(m, "fixed_point_steps"))


def test_fixed_point_steps_come_from_the_probe_crops(tmp_path):
    from export.onnx_export import SPARSEMAX_STEP_MARGIN, fixed_point_steps_needed

    model, meta = _tiny()
    # scores far apart need more steps than near-uniform ones: the probe decides
    probe = (np.random.default_rng(2).normal(size=(6, 3, 64, 64)).astype(np.float32) * 8,
             np.zeros(6, np.int64))
    needed = fixed_point_steps_needed(model, torch.from_numpy(probe[0]), torch.from_numpy(probe[1]))
    info = export_onnx(model, meta, tmp_path / "m.onnx", probe=probe)
    assert info.sparsemax_steps == {k: v + SPARSEMAX_STEP_MARGIN for k, v in needed.items()}
    with pytest.raises(PoselectrError, match="probe crops must be"):
        export_onnx(model, meta, tmp_path / "bad.onnx", probe=(probe[0][:, :, :32], probe[1]))
    with pytest.raises(PoselectrError, match="sparsemax form"):
        export_onnx(model, meta, tmp_path / "bad.onnx", sparsemax="bisection")


def _activation_scales(path) -> dict[str, float]:
    """Quantized tensor name -> its activation scale (the QuantizeLinear nodes' scales)."""
    proto = onnx.load(str(path))
    inits = {i.name: onnx.numpy_helper.to_array(i) for i in proto.graph.initializer}
    return {n.input[0]: float(inits[n.input[1]]) for n in proto.graph.node
            if n.op_type == "QuantizeLinear" and n.input[1] in inits and inits[n.input[1]].size == 1}


def test_percentile_and_entropy_clip_the_tails_minmax_keeps(exported, tmp_path):
    model, meta, path, _ = exported
    rng = np.random.default_rng(3)
    imgs = rng.normal(size=(16, 3, 64, 64)).astype(np.float32)
    imgs[0, :, :4, :4] = 25.0  # a rare extreme input: its tail reaches the activations
    idx = np.zeros(16, np.int64)
    scales = {}
    for method in ("minmax", "percentile", "entropy"):
        res = quantize_int8(path, tmp_path / f"{method}.onnx", imgs, idx, method, percentile=99.0)
        assert res.method == method
        scales[method] = _activation_scales(res.path)
    common = set(scales["minmax"]) & set(scales["percentile"]) & set(scales["entropy"])
    assert common
    for method in ("percentile", "entropy"):
        assert all(scales[method][k] <= scales["minmax"][k] * 1.001 for k in common), method
        assert sum(scales[method][k] < 0.9 * scales["minmax"][k] for k in common) >= len(common) // 4, method
    with pytest.raises(PoselectrError, match="unknown calibration method"):
        quantize_int8(path, tmp_path / "x.onnx", imgs, idx, "kl")


@pytest.mark.parametrize("flags, words", [
    (["--int8", "--calib", "c", "--calib-samples", "-5"], "--calib-samples takes a count"),
    (["--int8", "--calib", "c", "--max-add-drop", "1", "--max-drift-mm", "1"], "pass one budget"),
    (["--max-drift-mm", "1"], "--max-drift-mm is a budget for the int8 file: add --int8"),
    (["--int8"], "--int8 needs --calib"),
    (["--int8-weights", "s8"], "--int8-weights sets how the int8 file is quantized: add --int8"),
    (["--reduce-range"], "--reduce-range sets how the int8 file is quantized: add --int8"),
    (["--int8-rounding", "nearest"], "--int8-rounding sets how the int8 file is quantized: add --int8"),
    (["--int8-adds", "fused"], "--int8-adds sets how the int8 file is quantized: add --int8"),
    (["--int8-boundaries", "quantized"], "--int8-boundaries sets how the int8 file is quantized: add --int8"),
    (["--int8", "--calib", "c", "--max-add-drop", "1", "--val-samples", "0"], "--val-samples takes"),
])
def test_export_flags_are_checked_before_out_is_touched(tmp_path, capsys, flags, words):
    from poselectr.cli import main

    out = tmp_path / "m.onnx"
    out.write_bytes(b"the model a user already has")
    # the checkpoint is never read: the flags are refused first
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(out), *flags]) == 2
    assert words in capsys.readouterr().err
    assert out.read_bytes() == b"the model a user already has"


def test_export_out_must_be_an_onnx_file_path(tmp_path, capsys):
    from poselectr.cli import main

    for out, words in [(tmp_path, "is a folder; give a file path"), (tmp_path / "m.pt", "ending in .onnx")]:
        assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(out)]) == 2
        assert words in capsys.readouterr().err


def test_a_model_with_fine_features_exports_and_matches_torch(tmp_path):
    import onnxruntime as ort

    cfg = make_config("edge", input_size=64, dim=32, heads=2, head_hidden=32, num_objects=2, fine_features=True)
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    with torch.no_grad():
        model.fine_proj.weight.normal_(0, 0.2)  # not the zero start: the branch must count
        model.head.out.weight.normal_(0, 0.5)  # outputs that depend on the features
    _, meta = _tiny()
    export_onnx(model, meta, tmp_path / "fine.onnx")
    x, idx = torch.randn(3, 3, 64, 64), torch.tensor([0, 1, 1])
    sess = ort.InferenceSession(str(tmp_path / "fine.onnx"), providers=["CPUExecutionProvider"])
    (out,) = sess.run(None, {"image": x.numpy(), "obj_index": idx.numpy()})
    with torch.no_grad():
        ref = model(x, idx).numpy()
        model.fine_proj.weight.zero_()
        plain = model(x, idx).numpy()
    assert np.abs(out - ref).max() < 1e-4
    assert np.abs(out - plain).max() > 1e-3  # the exported graph carries the branch (10x the match tolerance)


def _int8_weight_extremes(path) -> tuple[int, int]:
    """(min, max) over the int8 weight initializers of a QDQ model."""
    from onnx import numpy_helper

    proto = onnx.load(str(path))
    vals = [numpy_helper.to_array(t) for t in proto.graph.initializer if t.data_type == onnx.TensorProto.INT8]
    vals = [v for v in vals if v.size > 1]  # zero points are scalars or all-zero vectors
    return min(int(v.min()) for v in vals), max(int(v.max()) for v in vals)


def test_reduce_range_keeps_weights_in_seven_bits(exported, tmp_path):
    """--reduce-range: weights in [-64, 64], which x86 AVX2's u8 x s8 int16 pair sums cannot
    saturate; the default uses the full [-127, 127]."""
    _, _, path, _ = exported
    imgs = np.random.default_rng(0).normal(size=(8, 3, 64, 64)).astype(np.float32)
    full = quantize_int8(path, tmp_path / "full.onnx", imgs, np.zeros(8, np.int64), weights="s8")
    reduced = quantize_int8(path, tmp_path / "rr.onnx", imgs, np.zeros(8, np.int64), reduce_range=True,
                            weights="s8")
    lo, hi = _int8_weight_extremes(full.path)
    assert hi > 63 or lo < -64
    lo, hi = _int8_weight_extremes(reduced.path)
    assert -64 <= lo and hi <= 64  # ORT's symmetric 7-bit range


def test_portable_weights_are_uint8_for_gemm_layers_and_int8_for_depthwise(exported, tmp_path):
    """The default scheme: uint8 weights where ONNX Runtime runs a GEMM (no int16 saturation on
    AVX2), int8 on depthwise convs (its depthwise kernel sums in int32, and runs 10-70x slower on
    uint8 weights); "s8" keeps int8 everywhere."""
    from onnx import numpy_helper

    _, _, path, _ = exported
    imgs = np.random.default_rng(0).normal(size=(8, 3, 64, 64)).astype(np.float32)
    fp32 = onnx.load(str(path))
    groups = {n.input[1]: next((a.i for a in n.attribute if a.name == "group"), 1)
              for n in fp32.graph.node if n.op_type == "Conv"}
    for scheme in ("portable", "s8"):
        proto = onnx.load(str(quantize_int8(path, tmp_path / f"{scheme}.onnx", imgs, np.zeros(8, np.int64),
                                            weights=scheme).path))
        types = {t.name.removesuffix("_quantized"): t.data_type for t in proto.graph.initializer
                 if t.name.endswith("_quantized")}
        depthwise = {w for w, g in groups.items() if g > 1 and w in types}
        gemm = {w for w, g in groups.items() if g == 1 and w in types}
        assert depthwise and gemm
        assert {types[w] for w in depthwise} == {onnx.TensorProto.INT8}
        want = onnx.TensorProto.UINT8 if scheme == "portable" else onnx.TensorProto.INT8
        assert {types[w] for w in gemm} == {want}, scheme
        if scheme == "portable":  # symmetric: zero point 128, the full 8 bits used
            w = next(iter(gemm))
            q = numpy_helper.to_array(next(t for t in proto.graph.initializer if t.name == w + "_quantized"))
            assert q.min() < 32 and q.max() > 223
    with pytest.raises(PoselectrError, match="portable or s8"):
        quantize_int8(path, tmp_path / "x.onnx", imgs, np.zeros(8, np.int64), weights="u4")


def test_a_crop_geometry_model_exports_a_third_input_and_quantizes_with_the_crops_geometry(tmp_path):
    from dataclasses import replace

    from runtime.session import PoseSession

    cfg = make_config("edge", input_size=64, dim=32, heads=2, head_hidden=32, num_objects=2, crop_geometry=True)
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    with torch.no_grad():
        model.head.geometry.weight.normal_(0, 0.5)  # not the zero start: the input must count
        model.head.out.weight.normal_(0, 0.5)
    _, plain_meta = _tiny()
    meta = replace(plain_meta, crop_geometry=True)
    with pytest.raises(PoselectrError, match="crop_geometry=False"):
        export_onnx(model, plain_meta, tmp_path / "wrong.onnx")
    path = tmp_path / "geo.onnx"
    export_onnx(model, meta, path)
    gen = torch.Generator().manual_seed(1)
    x, idx = torch.randn(3, 3, 64, 64, generator=gen), torch.tensor([0, 1, 1])
    geo = torch.tensor([[0.3, -0.2, 0.1], [-0.1, 0.0, 0.3], [0.0, 0.35, 0.2]])
    sess = PoseSession(path)
    assert sess.metadata.crop_geometry
    out = sess.infer(x.numpy(), idx.numpy(), geo.numpy())
    with torch.no_grad():
        ref = model(x, idx, geo).numpy()
        moved = model(x, idx, geo.flip(0)).numpy()
    assert np.abs(out - ref).max() < 1e-4
    assert np.abs(sess.infer(x.numpy(), idx.numpy(), geo.flip(0).numpy()) - moved).max() < 1e-4
    assert np.abs(moved - ref).max() > 1e-2  # the graph reads the geometry
    # int8: calibrated with the crops' geometry, which it needs
    images = torch.randn(24, 3, 64, 64, generator=gen).numpy()
    obj = np.arange(24) % 2
    geos = (np.random.default_rng(0).uniform(-0.4, 0.4, (24, 3)) * [1, 1, 0.5] + [0, 0, 0.25]).astype(np.float32)
    with pytest.raises(PoselectrError, match="reads each crop's geometry"):
        quantize_int8(path, tmp_path / "geo.int8.onnx", images, obj)
    res = quantize_int8(path, tmp_path / "geo.int8.onnx", images, obj, geometry=geos)
    assert [n for n in res.excluded_nodes if "/head/geometry/" in n]  # the input's layer stays float
    s8 = PoseSession(tmp_path / "geo.int8.onnx")
    assert s8.metadata.crop_geometry and s8.metadata.precision == "int8"
    q = s8.infer(x.numpy(), idx.numpy(), geo.numpy())
    assert np.abs(q - out).max() < 0.25 * np.abs(moved - ref).max()  # int8 error well under the input's effect
