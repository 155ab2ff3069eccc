"""Helpers for the export tests: small hand-built ONNX graphs with a poselectr model's interface."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT, OUTPUT_POSE, ModelMetadata, ObjectInfo
from runtime.model_file import set_metadata, write_model


def write_pose_graph(path, nodes: list, features: str, initializers: list, size: int) -> None:
    """Write `nodes` (image (N,3,size,size) -> `features` (N,12)) as a poselectr model file.

    The object index is an input of every poselectr model; here it is added times zero to the
    features, so the pose output is `features`. One object, the edge preset's metadata.
    """
    nodes = list(nodes) + [
        helper.make_node("Cast", [INPUT_OBJECT], ["o"], to=TensorProto.FLOAT, name="cast"),
        helper.make_node("Unsqueeze", ["o", "ax"], ["o1"], name="unsq"),
        helper.make_node("Mul", ["o1", "zero"], ["o0"], name="mul"),
        helper.make_node("Add", [features, "o0"], [OUTPUT_POSE], name="add_object"),
    ]
    graph = helper.make_graph(
        nodes, "test_model",
        [helper.make_tensor_value_info(INPUT_IMAGE, TensorProto.FLOAT, ["N", 3, size, size]),
         helper.make_tensor_value_info(INPUT_OBJECT, TensorProto.INT64, ["N"])],
        [helper.make_tensor_value_info(OUTPUT_POSE, TensorProto.FLOAT, ["N", 12])],
        list(initializers) + [numpy_helper.from_array(np.array([1], np.int64), "ax"),
                              numpy_helper.from_array(np.zeros(1, np.float32), "zero")])
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    proto.ir_version = 8
    objects = (ObjectInfo(1, "obj1", 0.1, False, (-0.05,) * 3, (0.1,) * 3),)
    set_metadata(proto, ModelMetadata(input_size=size, objects=objects, preset="edge"))
    onnx.checker.check_model(proto)
    write_model(proto, path)


def run_pose_graph(path, x: np.ndarray) -> np.ndarray:
    """(N, 12) outputs of the model file at `path` on images `x` (N, 3, S, S), object index 0."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {INPUT_IMAGE: x, INPUT_OBJECT: np.zeros(len(x), np.int64)})[0]


def optimized_op_types(path, tmp_path) -> list[str]:
    """The op types ONNX Runtime runs for the file at `path`, after its graph optimisations."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    so.log_severity_level = 3
    ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return [n.op_type for n in onnx.load(so.optimized_model_filepath).graph.node]


@pytest.fixture
def run_pose():
    """`run_pose_graph`."""
    return run_pose_graph


@pytest.fixture
def ort_op_types():
    """`optimized_op_types`."""
    return optimized_op_types


@pytest.fixture
def pose_graph():
    """`write_pose_graph`, for tests that build their own small graphs."""
    return write_pose_graph
