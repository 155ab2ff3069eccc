"""The "portable" int8 weights: exact on every x86-64 CPU, and biases that fit int32.

ONNX Runtime's u8 x s8 GEMM on x86-64 CPUs without VNNI (AVX2 only) adds pairs of products into
int16 (vpmaddubsw) and saturates when activations and weights are both near full range; the
shipped Dec 17 int8 file lost 5.4 points on such a host. The "portable" scheme gives GEMM weights
uint8, which that CPU widens to 16 bits before multiplying. On a VNNI or ARM host both schemes
are exact and the saturation test passes either way; on an AVX2 host it fails if the GEMM
weights are int8.
"""

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from export.quantize import quantize_int8
from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT

SIZE = 16


def _conv_model(write, path, w1: np.ndarray, b1: np.ndarray, w2: np.ndarray) -> None:
    """image (N,3,16,16) -> 1x1 conv w1 + b1 -> Relu -> 1x1 conv w2 (to 12) -> mean -> (N,12)."""
    nodes = [
        helper.make_node("Conv", [INPUT_IMAGE, "w1", "b1"], ["c1"], name="conv1"),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "w2"], ["c2"], name="conv2"),
        helper.make_node("GlobalAveragePool", ["c2"], ["g"], name="pool"),
        helper.make_node("Flatten", ["g"], ["f"], name="flat"),
    ]
    write(path, nodes, "f", [numpy_helper.from_array(w1.astype(np.float32), "w1"),
                           numpy_helper.from_array(b1.astype(np.float32), "b1"),
                           numpy_helper.from_array(w2.astype(np.float32), "w2")], SIZE)


def _run(path, x: np.ndarray) -> np.ndarray:
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {INPUT_IMAGE: x, INPUT_OBJECT: np.zeros(len(x), np.int64)})[0]


def _relative_error(fp32, int8, x: np.ndarray) -> float:
    ref = _run(fp32, x)
    return float(np.abs(_run(int8, x) - ref).max() / np.abs(ref).max())


def test_portable_int8_weights_do_not_saturate_on_this_cpu(tmp_path, pose_graph):
    """All weights positive and alike, so every pair of u8 x s8 products reaches 2 x 255 x 127 =
    64,770 > 32,767 on inputs near the calibrated maximum."""
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    _conv_model(pose_graph, fp32, 0.9 + 0.1 * rng.random((32, 3, 1, 1)), np.zeros(32),
                (0.9 + 0.1 * rng.random((12, 32, 1, 1))) / 32)
    calib = rng.random((16, 3, SIZE, SIZE)).astype(np.float32)
    calib[:4] = 0.95 + 0.05 * calib[:4]  # crops like the test input, so its range is calibrated
    res = quantize_int8(fp32, tmp_path / "m.int8.onnx", calib, np.zeros(16, np.int64), exclude=[])
    kinds = {t.name: t.data_type for t in onnx.load(str(res.path)).graph.initializer}
    assert {kinds["w1_quantized"], kinds["w2_quantized"]} == {TensorProto.UINT8}
    x = (0.95 + 0.05 * rng.random((4, 3, SIZE, SIZE))).astype(np.float32)  # near the calibrated max
    err = _relative_error(fp32, res.path, x)
    # 0.2% with portable weights on an AVX2 host; int8 weights read 44% there
    assert err < 0.02, f"int8 output {err:.1%} off the fp32 one: the int16 pair sums saturated"


def test_a_channel_with_tiny_weights_keeps_its_bias(tmp_path, pose_graph):
    """Bias scale = input scale x weight scale, so a channel whose weights are ~0 would clip a
    large bias to int32 (the stage 4 edge model read a bias of -5.9 back as -0.76); its weight
    scale is widened until the bias fits."""
    rng = np.random.default_rng(0)
    w1 = rng.normal(size=(8, 3, 1, 1))
    w1[0] = 1e-9  # a dead channel: its output is its bias
    b1 = np.zeros(8)
    b1[0] = 5.0
    fp32 = tmp_path / "m.onnx"
    _conv_model(pose_graph, fp32, w1, b1, rng.random((12, 8, 1, 1)))
    calib = rng.random((16, 3, SIZE, SIZE)).astype(np.float32)
    res = quantize_int8(fp32, tmp_path / "m.int8.onnx", calib, np.zeros(16, np.int64), exclude=[])
    inits = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(res.path)).graph.initializer}
    bias = inits["b1_quantized"].astype(np.float64) * inits["b1_quantized_scale"]
    assert abs(bias[0] - 5.0) < 1e-3, bias[0]
    assert _relative_error(fp32, res.path, calib[:4]) < 0.02
