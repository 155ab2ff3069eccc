"""Residual adds of quantized activations stay float, out of ONNX Runtime's QLinearAdd fusion,
whose rounding differs between x86-64 and ARM (the first difference between the two CPUs on the
edge model)."""

import numpy as np
from onnx import helper, numpy_helper

from export.quantize import quantize_int8
from runtime.metadata import INPUT_IMAGE

SIZE = 8


def _residual_model(write, path, rng) -> None:
    """image -> conv a -> Relu -> conv b; a + b (the residual add) -> conv c -> mean -> (N, 12)."""
    weights = [numpy_helper.from_array((rng.normal(size=shape) * 0.5).astype(np.float32), name)
               for name, shape in (("wa", (8, 3, 1, 1)), ("wb", (8, 8, 1, 1)), ("wc", (12, 8, 1, 1)))]
    nodes = [
        helper.make_node("Conv", [INPUT_IMAGE, "wa"], ["a"], name="conv_a"),
        helper.make_node("Relu", ["a"], ["ra"], name="relu_a"),
        helper.make_node("Conv", ["ra", "wb"], ["b"], name="conv_b"),
        helper.make_node("Add", ["ra", "b"], ["s"], name="residual"),
        helper.make_node("Conv", ["s", "wc"], ["c"], name="conv_c"),
        helper.make_node("ReduceMean", ["c"], ["g"], axes=[2, 3], keepdims=0, name="pool"),
    ]
    write(path, nodes, "g", weights, SIZE)


def test_the_residual_add_is_not_fused_into_qlinearadd(tmp_path, pose_graph, ort_op_types, run_pose):
    rng = np.random.default_rng(0)
    fp32 = tmp_path / "m.onnx"
    _residual_model(pose_graph, fp32, rng)
    calib = rng.random((16, 3, SIZE, SIZE)).astype(np.float32)
    idx = np.zeros(16, np.int64)
    kept = quantize_int8(fp32, tmp_path / "float.int8.onnx", calib, idx, exclude=[]).path
    fused = quantize_int8(fp32, tmp_path / "fused.int8.onnx", calib, idx, exclude=[], float_adds=False).path
    assert "QLinearAdd" in ort_op_types(fused, tmp_path)  # what ONNX Runtime does by itself
    ops = ort_op_types(kept, tmp_path)
    assert "QLinearAdd" not in ops and "Sum" in ops and "QLinearConv" in ops
    # the model that runs is the same one: only where the addition is rounded moves
    x = rng.random((4, 3, SIZE, SIZE)).astype(np.float32)
    ref, a, b = run_pose(fp32, x), run_pose(kept, x), run_pose(fused, x)
    scale = np.abs(ref).max()
    assert np.abs(a - ref).max() < 0.05 * scale and np.abs(a - b).max() < 0.05 * scale
