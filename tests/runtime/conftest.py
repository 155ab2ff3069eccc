"""Tiny ONNX models with poselectr metadata, built with onnx.helper, for the runtime tests.

They exercise the runtime's machinery (loading, checking, batching, decoding), not a network:

* ``table``: ``pose = table[obj_index]`` (plus 0 x mean(image), so the image input is used);
  a known code per object gives back a known pose.
* ``probe``: rotation from the table, translation codes = per-channel mean of the input crop,
  so a test can see what preprocessing fed the model (colour order, normalization, crop place).
* ``geometry``: a third input ``crop_geometry`` (B, 3); rotation from the table, translation
  codes = that input, so a test can see the crop geometry the runtime fed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from runtime.metadata import METADATA_KEY, ModelMetadata, ObjectInfo


def make_metadata(
    input_size: int = 32,
    obj_ids: tuple[int, ...] = (1,),
    translation: str = "site",
    **kwargs,
) -> ModelMetadata:
    objects = tuple(
        ObjectInfo(
            obj_id=i,
            name=f"obj_{i:06d}",
            diameter=0.1,
            symmetric=False,
            bbox_min=(-0.05, -0.05, -0.05),
            bbox_size=(0.1, 0.1, 0.1),
        )
        for i in obj_ids
    )
    return ModelMetadata(input_size=input_size, objects=objects, translation=translation, **kwargs)


def build_model(
    path: Path,
    table: np.ndarray,
    metadata: ModelMetadata | None = None,
    *,
    kind: str = "table",
    graph_size: int | None = None,
    batch: int | str = "batch",
    metadata_json: str | None = None,
    extra_props: dict[str, str] | None = None,
    with_metadata: bool = True,
) -> Path:
    """Write a model; `graph_size` overrides the graph's S (to disagree with the metadata)."""
    table = np.asarray(table, dtype=np.float32).reshape(-1, 12)
    S = graph_size if graph_size is not None else (metadata.input_size if metadata else 32)
    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, [batch, 3, S, S])
    obj = helper.make_tensor_value_info("obj_index", TensorProto.INT64, [batch])
    pose = helper.make_tensor_value_info("pose", TensorProto.FLOAT, [batch, 12])
    inits = [
        numpy_helper.from_array(table, "table"),
        numpy_helper.from_array(np.array([1], np.int64), "one_axis"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
    ]
    nodes = [helper.make_node("Gather", ["table", "obj_index"], ["rows"], axis=0)]
    if kind == "table":
        nodes += [
            helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=0),
            helper.make_node("Unsqueeze", ["m", "one_axis"], ["m1"]),
            helper.make_node("Mul", ["m1", "zero"], ["z"]),
            helper.make_node("Add", ["rows", "z"], ["pose"]),
        ]
    elif kind == "probe":
        inits += [
            numpy_helper.from_array(np.array([0], np.int64), "s0"),
            numpy_helper.from_array(np.array([9], np.int64), "s9"),
        ]
        nodes += [
            helper.make_node("Slice", ["rows", "s0", "s9", "one_axis"], ["rot"]),
            helper.make_node("ReduceMean", ["image"], ["means"], axes=[2, 3], keepdims=0),
            helper.make_node("Concat", ["rot", "means"], ["pose"], axis=1),
        ]
    elif kind == "geometry":
        inits += [
            numpy_helper.from_array(np.array([0], np.int64), "s0"),
            numpy_helper.from_array(np.array([9], np.int64), "s9"),
        ]
        nodes += [
            helper.make_node("Slice", ["rows", "s0", "s9", "one_axis"], ["rot"]),
            helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=0),
            helper.make_node("Unsqueeze", ["m", "one_axis"], ["m1"]),
            helper.make_node("Mul", ["m1", "zero"], ["z"]),
            helper.make_node("Add", ["crop_geometry", "z"], ["code"]),
            helper.make_node("Concat", ["rot", "code"], ["pose"], axis=1),
        ]
    else:
        raise ValueError(kind)
    inputs = [image, obj]
    if kind == "geometry":
        inputs.append(helper.make_tensor_value_info("crop_geometry", TensorProto.FLOAT, [batch, 3]))
    graph = helper.make_graph(nodes, "poselectr_test", inputs, [pose], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    props = dict(extra_props or {})
    if not with_metadata:
        pass
    elif metadata_json is not None:
        props[METADATA_KEY] = metadata_json
    elif metadata is not None:
        props[METADATA_KEY] = metadata.to_json()
    for k, v in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation from XYZ Euler angles [rad] (a test helper, float64)."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@pytest.fixture
def model_factory(tmp_path):
    """``model_factory(table, metadata, **kw) -> Path`` writing into the test's tmp_path."""
    counter = iter(range(1000))

    def make(table, metadata=None, name: str | None = None, **kw) -> Path:
        path = tmp_path / (name or f"model_{next(counter)}.onnx")
        return build_model(path, table, metadata if metadata is not None else make_metadata(), **kw)

    return make


@pytest.fixture(scope="session")
def helpers():
    """The builders above, for test modules (importlib mode cannot import conftest by name)."""
    import types

    return types.SimpleNamespace(
        make_metadata=make_metadata, build_model=build_model, rotation=rotation
    )
