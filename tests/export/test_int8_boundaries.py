"""No quantization where int8 computes nothing: the image input, and the Gemm/MatMul outputs
that only float ops read, stay float; every product still runs in an integer kernel."""

import copy

import numpy as np
import onnx
from onnx import helper, numpy_helper

from export.float_ops import boundaries_in_float
from export.quantize import quantize_int8
from runtime.metadata import INPUT_IMAGE

SIZE = 8


def _model(write, path, rng) -> None:
    """image -> conv -> Relu -> pool -> Gemm g1 -> Erf (float) -> Gemm g2 -> Gemm g3 -> Reshape
    -> Gemm g4 -> (N, 12).

    g1's output reaches only a float op; g2's is read by g3, an int8 product, directly; g3's by
    g4 through a reshape; g4's only by the float Add that makes the pose output."""
    shapes = (("w0", (8, 3, 3, 3)), ("w1", (16, 8)), ("w2", (16, 16)), ("w3", (16, 16)), ("w4", (12, 16)))
    weights = [numpy_helper.from_array((rng.normal(size=s) * 0.4).astype(np.float32), n) for n, s in shapes]
    weights.append(numpy_helper.from_array(np.array([-1, 16], np.int64), "flat"))
    nodes = [
        helper.make_node("Conv", [INPUT_IMAGE, "w0"], ["c"], pads=[1, 1, 1, 1], name="stem"),
        helper.make_node("Relu", ["c"], ["r"], name="relu"),
        helper.make_node("GlobalAveragePool", ["r"], ["p"], name="pool"),
        helper.make_node("Flatten", ["p"], ["f"], name="flatten"),
        helper.make_node("Gemm", ["f", "w1"], ["g1"], transB=1, name="g1"),
        helper.make_node("Erf", ["g1"], ["e"], name="erf"),
        helper.make_node("Gemm", ["e", "w2"], ["g2"], transB=1, name="g2"),
        helper.make_node("Gemm", ["g2", "w3"], ["g3"], transB=1, name="g3"),
        helper.make_node("Reshape", ["g3", "flat"], ["g3r"], name="reshape"),
        helper.make_node("Gemm", ["g3r", "w4"], ["g4"], transB=1, name="g4"),
    ]
    write(path, nodes, "g4", weights, SIZE)


def _quantized_tensors(proto) -> set[str]:
    inits = {t.name for t in proto.graph.initializer}
    return {n.input[0] for n in proto.graph.node if n.op_type == "QuantizeLinear" and n.input[0] not in inits}


def _files(tmp_path, pose_graph):
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    _model(pose_graph, fp32, rng)
    calib = rng.random((32, 3, SIZE, SIZE)).astype(np.float32)
    idx = np.zeros(32, np.int64)
    lean = quantize_int8(fp32, tmp_path / "lean.int8.onnx", calib, idx, exclude=[]).path
    full = quantize_int8(fp32, tmp_path / "full.int8.onnx", calib, idx, exclude=[], float_boundaries=False).path
    return fp32, lean, full


def test_only_the_quantizations_int8_computes_nothing_with_are_dropped(tmp_path, pose_graph, ort_op_types):
    _, lean, full = _files(tmp_path, pose_graph)
    assert {INPUT_IMAGE, "g1", "g2", "g3"} <= _quantized_tensors(onnx.load(str(full)))  # the quantizer's own
    proto = onnx.load(str(lean))
    kept = _quantized_tensors(proto)
    assert INPUT_IMAGE not in kept and "g1" not in kept and "g4" not in kept
    assert {"g2", "g3"} <= kept  # g3 reads g2 directly, g4 reads g3 through the reshape: int8 inputs
    # the removed pairs' scales and zero points went with them
    read = {i for n in proto.graph.node for i in n.input}
    assert all(t.name in read for t in proto.graph.initializer)
    # what ONNX Runtime runs: the same integer products, the stem (3 input channels) in float
    before, after = ort_op_types(full, tmp_path), ort_op_types(lean, tmp_path)
    assert after.count("QGemm") == before.count("QGemm") == 4
    assert "Gemm" not in after and "FusedGemm" not in after
    assert "QLinearConv" in before and "QLinearConv" not in after


def test_float_boundaries_bring_the_int8_file_closer_to_fp32(tmp_path, pose_graph, run_pose):
    fp32, lean, full = _files(tmp_path, pose_graph)
    x = np.random.default_rng(7).random((64, 3, SIZE, SIZE)).astype(np.float32)
    ref = run_pose(fp32, x)
    err_lean, err_full = (float(np.abs(run_pose(p, x) - ref).mean()) for p in (lean, full))
    assert err_lean < 0.97 * err_full, (err_lean, err_full)  # measured 0.92x (0.82-0.94 over seeds)


def test_boundaries_in_float_is_idempotent(tmp_path, pose_graph):
    _, lean, _ = _files(tmp_path, pose_graph)
    proto = onnx.load(str(lean))
    again = copy.deepcopy(proto)
    assert boundaries_in_float(again) == 0
    assert [n.name for n in again.graph.node] == [n.name for n in proto.graph.node]
