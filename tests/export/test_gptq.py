"""GPTQ weight rounding: the layer's output error, not each weight's, is what it minimises."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.gptq import conv_patches, gptq_round
from export.quantize import quantize_int8
from runtime.errors import PoselectrError
from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT

SIZE = 16


def _output_error(w, q, s, zp, h):
    d = w - (q - zp[:, None]) * s[:, None]
    return float(np.einsum("ok,km,om->", d, h, d)) if h.ndim == 2 else float(np.einsum("ok,okm,om->", d, h, d))


def _correlated_inputs(rng, k, n=4000):
    """Inputs like neighbouring pixels: a shared part plus a little of their own, mean > 0."""
    common = rng.normal(size=(n, 1))
    return 0.5 + common + 0.1 * rng.normal(size=(n, k))


def test_gptq_lowers_the_output_error_of_correlated_inputs():
    rng = np.random.default_rng(0)
    x = _correlated_inputs(rng, 27)
    h = x.T @ x / len(x)
    w = rng.normal(size=(16, 27)) * 0.1
    s = np.abs(w).max(axis=1) / 127
    zp = np.zeros(16)
    nearest = np.clip(np.round(w / s[:, None]), -127, 127)
    q = gptq_round(w, h, s, zp, -127, 127)
    assert q.min() >= -127 and q.max() <= 127
    assert _output_error(w, q, s, zp, h) < 0.3 * _output_error(w, nearest, s, zp, h)


def test_gptq_with_uncorrelated_inputs_is_nearest_rounding():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(8, 9))
    s = np.abs(w).max(axis=1) / 127
    zp = np.full(8, 128.0)
    q = gptq_round(w, np.diag(rng.uniform(0.5, 2.0, 9)), s, zp, 1, 255)
    np.testing.assert_array_equal(q, np.clip(np.round(w / s[:, None]) + 128, 1, 255))


def test_gptq_per_channel_hessians_and_the_range_are_kept():
    """A depthwise conv: each channel its own inputs; integers stay in the quantizer's range."""
    rng = np.random.default_rng(2)
    hs = np.stack([(lambda x: x.T @ x / len(x))(_correlated_inputs(rng, 9, 500)) for _ in range(6)])
    w = rng.normal(size=(6, 9))
    s = np.abs(w).max(axis=1) / 63  # 7-bit weights
    zp = np.zeros(6)
    q = gptq_round(w, hs, s, zp, -63, 63)
    assert q.min() >= -63 and q.max() <= 63
    nearest = np.clip(np.round(w / s[:, None]), -63, 63)
    assert _output_error(w, q, s, zp, hs) < _output_error(w, nearest, s, zp, hs)


def test_gptq_rounds_each_depthwise_channel_with_its_own_hessian():
    """Row i of a per-row (depthwise) call is the single-row call with H_i, whatever the others."""
    rng = np.random.default_rng(4)
    hs = []
    for _ in range(5):  # each channel's inputs correlated in its own way
        mix = rng.normal(size=(9, 9)) * rng.uniform(0.1, 3.0, size=9)
        x = rng.normal(size=(300, 9)) @ mix + rng.uniform(-1, 1)
        hs.append(x.T @ x / len(x))
    hs = np.stack(hs)
    w = rng.normal(size=(5, 9))
    s = np.abs(w).max(axis=1) / 127
    zp = np.zeros(5)
    q = gptq_round(w, hs, s, zp, -127, 127)
    for i in range(5):
        np.testing.assert_array_equal(q[i], gptq_round(w[i:i + 1], hs[i], s[i:i + 1], zp[i:i + 1], -127, 127)[0])
    # and the channels' Hessians are not interchangeable: the reversed stack rounds differently
    assert (q != gptq_round(w, hs[::-1], s, zp, -127, 127)).any()


def test_conv_patches_are_what_the_conv_multiplies():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2, 3, 9, 9)).astype(np.float32)
    w = rng.normal(size=(4, 3, 3, 3)).astype(np.float32)
    node = helper.make_node("Conv", ["x", "w"], ["y"], pads=[1, 0, 1, 2], strides=[2, 2])
    graph = helper.make_graph([node], "c", [helper.make_tensor_value_info("x", TensorProto.FLOAT, x.shape)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
                              [numpy_helper.from_array(w, "w")])
    y = ort.InferenceSession(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
                             .SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    cols = conv_patches(x, node, (3, 3))  # (C, 9, N*Ho*Wo)
    mine = w.reshape(4, -1) @ cols.reshape(27, -1)
    np.testing.assert_allclose(mine.reshape(4, 2, *y.shape[2:]).transpose(1, 0, 2, 3), y, atol=1e-4)


def _smooth_conv_model(write, path, rng, bias2=False):
    """image (N,3,16,16) -> 3x3 conv (16) -> Relu -> 3x3 conv (12) -> mean -> (N,12): a stem."""
    w1 = rng.normal(size=(16, 3, 3, 3)) * 0.3
    w2 = rng.normal(size=(12, 16, 3, 3)) * 0.1
    nodes = [
        helper.make_node("Conv", [INPUT_IMAGE, "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "w2"] + ["b2"] * bias2, ["c2"], name="conv2", pads=[1, 1, 1, 1]),
        helper.make_node("ReduceMean", ["c2"], ["g"], name="pool", axes=[2, 3], keepdims=0),
    ]
    write(path, nodes, "g", [numpy_helper.from_array(w1.astype(np.float32), "w1"),
                             numpy_helper.from_array(np.full(16, 0.1, np.float32), "b1"),
                             numpy_helper.from_array(w2.astype(np.float32), "w2")]
          + [numpy_helper.from_array(np.linspace(-0.2, 0.2, 12).astype(np.float32), "b2")] * bias2, SIZE)


def _depthwise_model(write, path, rng):
    """image -> 3x3 conv (8) -> Relu -> 3x3 depthwise, stride 2 -> Relu -> 3x3 conv dilated 2 (12)
    -> mean: Lite0's depthwise convs and the paper preset's dilated ones."""
    w1 = rng.normal(size=(8, 3, 3, 3)) * 0.3
    wd = rng.normal(size=(8, 1, 3, 3)) * 0.5
    w2 = rng.normal(size=(12, 8, 3, 3)) * 0.1
    nodes = [
        helper.make_node("Conv", [INPUT_IMAGE, "w1"], ["c1"], name="conv1", pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "wd"], ["cd"], name="depthwise", group=8, strides=[2, 2],
                         pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["cd"], ["rd"], name="relud"),
        helper.make_node("Conv", ["rd", "w2"], ["c2"], name="dilated", dilations=[2, 2], pads=[2, 2, 2, 2]),
        helper.make_node("ReduceMean", ["c2"], ["g"], name="pool", axes=[2, 3], keepdims=0),
    ]
    write(path, nodes, "g", [numpy_helper.from_array(a.astype(np.float32), n)
                             for n, a in (("w1", w1), ("wd", wd), ("w2", w2))], SIZE)


def _images(rng, n):
    """Smooth images (neighbouring pixels alike), as photos are."""
    coarse = rng.normal(size=(n, 3, 5, 5))
    up = np.kron(coarse, np.ones((1, 1, 4, 4)))[:, :, :SIZE, :SIZE]
    return (up + 0.05 * rng.normal(size=up.shape)).astype(np.float32)


def _both_roundings(fp32, tmp_path, rng, run, tag="", roundings=("nearest", "gptq"), **options):
    """({rounding: int8 file}, {rounding: mean squared output error vs fp32 on held-out images})."""
    calib, held_out = _images(rng, 64), _images(rng, 32)
    files = {r: quantize_int8(fp32, tmp_path / f"{r}{tag}.int8.onnx", calib, np.zeros(64, np.int64),
                              exclude=[], rounding=r, **options).path
             for r in roundings}
    ref = run(fp32, held_out)
    return files, {r: float(np.mean((run(p, held_out) - ref) ** 2)) for r, p in files.items()}


def _initializers(path):
    return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}


def test_gptq_int8_file_is_closer_to_fp32_on_held_out_images(tmp_path, pose_graph, run_pose):
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    _smooth_conv_model(pose_graph, fp32, rng)
    files, err = _both_roundings(fp32, tmp_path, rng, run_pose)
    assert err["gptq"] < 0.8 * err["nearest"], err
    q = {r: _initializers(p) for r, p in files.items()}
    # the grid is the quantizer's: same scales and zero points, integers moved only a little
    assert q["gptq"].keys() == q["nearest"].keys()
    for name in q["gptq"]:
        if not name.endswith("_quantized"):
            np.testing.assert_array_equal(q["gptq"][name], q["nearest"][name])
    moved = np.abs(q["gptq"]["w1_quantized"].astype(int) - q["nearest"]["w1_quantized"].astype(int))
    assert 0 < moved.max() <= 8


def test_an_unknown_rounding_is_refused(tmp_path, pose_graph):
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    _smooth_conv_model(pose_graph, fp32, rng)
    with pytest.raises(PoselectrError,
                       match="unknown int8 weight rounding 'stochastic'; use sequential, gptq, nearest"):
        quantize_int8(fp32, tmp_path / "x.onnx", _images(rng, 4), np.zeros(4, np.int64), rounding="stochastic")


@pytest.mark.parametrize("options", [{}, {"reduce_range": True, "weights": "s8"}],
                         ids=["portable-8-bit", "s8-7-bit"])
def test_gptq_on_depthwise_and_dilated_convs(tmp_path, pose_graph, run_pose, options):
    """Lite0's depthwise convs and dilated convs re-rounded through quantize_int8, and no integer
    outside the range the quantizer used (7-bit weights stay 7-bit). int8 weights only where they
    cannot saturate on AVX2-only CPUs: 7-bit, and the depthwise conv's own int32 kernel."""
    fp32 = tmp_path / "m.onnx"
    _depthwise_model(pose_graph, fp32, np.random.default_rng(1))
    files, err = _both_roundings(fp32, tmp_path, np.random.default_rng(1), run_pose, **options)
    assert err["gptq"] < 0.9 * err["nearest"], err
    near, gptq = _initializers(files["nearest"]), _initializers(files["gptq"])
    for w in ("w1", "wd", "w2"):
        zp = near[f"{w}_zero_point"].astype(int).reshape(-1, 1, 1, 1)
        q, qn = gptq[f"{w}_quantized"].astype(int) - zp, near[f"{w}_quantized"].astype(int) - zp
        assert (q != qn).any(), f"{w} was not re-rounded"
        assert np.abs(q).max() <= np.abs(qn).max() <= (64 if options else 128), w


def test_the_sequential_target_maps_int8_inputs_to_the_fp32_outputs():
    """W* = argmin ||W X - W* X_q||^2, the least-squares fit of the fp32 outputs from the inputs
    the int8 graph gives; with X_q = X it is W itself."""
    from export.gptq import _Layer

    rng = np.random.default_rng(3)
    conv = helper.make_node("Conv", ["x", "w"], ["y"], name="c")  # 1x1, no padding
    w = rng.normal(size=(4, 6, 1, 1))
    x = rng.normal(size=(50, 6, 4, 4)).astype(np.float32)
    x_q = (x + 0.2 * np.roll(x, 1, axis=1) + 0.05 * rng.normal(size=x.shape)).astype(np.float32)
    layer = _Layer(conv, w, depthwise=False)
    layer.add(x, x_q)
    cols, cols_q = (conv_patches(a, conv, (1, 1))[:, 0] for a in (x, x_q))  # (6, M)
    best = np.linalg.lstsq(cols_q.T.astype(np.float64), (w.reshape(4, 6) @ cols).T, rcond=None)[0].T
    np.testing.assert_allclose(layer.target(damping=0.0), best, rtol=1e-4, atol=1e-6)  # float32 patches
    same = _Layer(conv, w, depthwise=False)
    same.add(x, x)
    np.testing.assert_allclose(same.target(damping=0.01), w.reshape(4, 6), atol=1e-12)


def test_the_depthwise_target_is_each_channels_own_least_squares_fit():
    """A depthwise conv's channel c reads only input channel c: its 9 weights are fitted to that
    channel's fp32 output from that channel's int8 patches alone."""
    from export.gptq import _Layer

    rng = np.random.default_rng(4)
    conv = helper.make_node("Conv", ["x", "w"], ["y"], name="dw", group=3, pads=[1, 1, 1, 1])
    w = rng.normal(size=(3, 1, 3, 3))
    x = rng.normal(size=(20, 3, 6, 6)).astype(np.float32)
    # an int8 input that is not a symmetric distortion of the fp32 one: C - H is not symmetric
    x_q = (x + 0.3 * np.roll(x, 1, axis=3) + 0.05 * rng.normal(size=x.shape)).astype(np.float32)
    layer = _Layer(conv, w, depthwise=True)
    layer.add(x, x_q)
    cols, cols_q = (conv_patches(a, conv, (3, 3)).astype(np.float64) for a in (x, x_q))  # (3, 9, M)
    for c in range(3):
        best = np.linalg.lstsq(cols_q[c].T, w[c].reshape(9) @ cols[c], rcond=None)[0]
        np.testing.assert_allclose(layer.target(damping=0.0)[c], best, rtol=1e-4, atol=1e-6)


def _tensor_error(model, fp32, tensor, images, per_channel_mean=False):
    """Mean squared (or, per channel, mean) difference of one intermediate tensor, int8 vs fp32."""
    from export.gptq import probe_session

    feed = {INPUT_IMAGE: images, INPUT_OBJECT: np.zeros(len(images), np.int64)}
    a, b = (probe_session(onnx.load(str(p)), [tensor]).run([tensor], feed)[0] for p in (model, fp32))
    return np.abs((a - b).mean(axis=(0, 2, 3))) if per_channel_mean else float(np.mean((a - b) ** 2))


@pytest.mark.parametrize("build", [_smooth_conv_model, _depthwise_model], ids=["conv", "depthwise"])
def test_sequential_rounding_fits_each_layer_to_its_int8_inputs(tmp_path, pose_graph, build):
    """The last conv reads the int8 output of the layers before it: fitted to those inputs, its
    output is closer to fp32's than per-layer GPTQ's, on the calibration images (what it
    minimises) and on held-out ones. The first conv reads the float image (a float boundary):
    there the fit changes nothing, and its integers are GPTQ's."""
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    build(pose_graph, fp32, rng)
    calib, held_out = _images(rng, 64), _images(rng, 256)
    files = {r: quantize_int8(fp32, tmp_path / f"{r}.int8.onnx", calib, np.zeros(64, np.int64),
                              exclude=[], rounding=r).path for r in ("gptq", "sequential")}
    for images, bound in ((calib, 0.96), (held_out, 0.98)):
        err = {r: _tensor_error(f, fp32, "c2", images) for r, f in files.items()}
        assert err["sequential"] < bound * err["gptq"], err
    gptq, seq = _initializers(files["gptq"]), _initializers(files["sequential"])
    np.testing.assert_array_equal(seq["w1_quantized"], gptq["w1_quantized"])
    assert (seq["w2_quantized"] != gptq["w2_quantized"]).any()


def test_sequential_rounding_corrects_each_channels_mean_error(tmp_path, pose_graph):
    """The int32 bias takes what is left of each channel's mean error on the calibration images,
    the small shift of a rounding error's mean, not a new bias."""
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    _smooth_conv_model(pose_graph, fp32, rng, bias2=True)
    calib = _images(rng, 64)
    files = {r: quantize_int8(fp32, tmp_path / f"{r}.int8.onnx", calib, np.zeros(64, np.int64),
                              exclude=[], rounding=r).path for r in ("gptq", "sequential")}
    mean = {r: _tensor_error(f, fp32, "c2", calib, per_channel_mean=True) for r, f in files.items()}
    assert mean["sequential"].max() < 0.1 * mean["gptq"].max(), mean
    gptq, seq = _initializers(files["gptq"]), _initializers(files["sequential"])
    moved = seq["b2_quantized"].astype(np.int64) - gptq["b2_quantized"]
    assert seq["b2_quantized"].dtype == np.int32 and moved.any()
    assert np.abs(moved * seq["b2_quantized_scale"]).max() < 0.05
