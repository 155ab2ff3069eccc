"""The shipped checkpoints and their int8 files promise the same decoding.

The runtime decodes a file with its own metadata and `eval --checkpoint` with the checkpoint's
objects, so a file left behind when its checkpoint gained a depth correction would ship poses
that no parity run measured. (The parity suite runs the edge pair on rendered scenes; the LM-O
pair is meant for real photos, which CI does not have, so this check is all CI has of it.)"""

import json
from pathlib import Path

import pytest

ASSETS = Path(__file__).resolve().parents[2] / "poselectr" / "assets"


@pytest.mark.parametrize("name", ["edge", "lmo"])
def test_a_shipped_int8_file_carries_its_checkpoints_objects_and_depth_correction(name):
    from poselectr.checkpoint import load_checkpoint
    from poselectr.config import ModelConfig
    from poselectr.evaluate import objects_from_checkpoint
    from runtime.session import PoseSession

    ckpt = load_checkpoint(ASSETS / f"{name}.pt")
    meta = PoseSession(ASSETS / f"{name}.int8.onnx").metadata
    ours = objects_from_checkpoint(ckpt)
    assert [o.obj_id for o in meta.objects] == [o.obj_id for o in ours]
    assert [o.depth_correction for o in meta.objects] == [o.depth_correction for o in ours]
    assert ModelConfig(**meta.model_config) == ckpt["config_obj"].model
    assert meta.precision == "int8"
    # the camera rolls it was trained on, which decide whether turned test-time crops are open to it
    from poselectr.checkpoint import camera_roll_of

    assert meta.camera_roll == camera_roll_of(ckpt) == {"edge": (-180.0, 180.0), "lmo": None}[name]
    # the outlines the tracker centres its boxes on (`run --track`), in both files since Dec 21
    assert all(len(o.outline) >= 4 for o in meta.objects), [len(o.outline) for o in meta.objects]
    if name == "lmo":  # BOP's LM-O ids, with the real dataset's symmetries; corrected since Dec 21
        assert [o.obj_id for o in ours] == [1, 5, 6, 8, 9, 10, 11, 12]
        assert [o.symmetric for o in ours] == [False] * 5 + [True, True, False]
        assert all(len(o.depth_correction) == 2 for o in ours)


@pytest.mark.parametrize("name", ["edge", "lmo"])
def test_a_shipped_int8_file_adds_its_residuals_in_float(name):
    """ONNX Runtime's QLinearAdd rounds differently on ARM and x86-64; the shipped files keep
    their residual adds out of it (export's `--int8-adds float`, Dec 21)."""
    import onnx

    g = onnx.load(str(ASSETS / f"{name}.int8.onnx")).graph
    inits = {t.name for t in g.initializer}
    dequantized = {n.output[0] for n in g.node if n.op_type == "DequantizeLinear" and n.input[0] not in inits}
    fused = [n.name for n in g.node if n.op_type == "Add" and all(i in dequantized for i in n.input)]
    assert not fused, fused
    assert sum(n.op_type == "Sum" for n in g.node) >= 6  # Lite0's residual adds


@pytest.mark.parametrize("name", ["edge", "lmo"])
def test_a_shipped_int8_file_quantizes_only_where_int8_computes(name):
    """No Q/DQ round trip on the image or before a float op (export's `--int8-boundaries float`):
    each cost the edge model drift and bought no integer kernel."""
    import onnx

    from export.float_ops import boundaries_in_float
    from runtime.metadata import INPUT_IMAGE

    proto = onnx.load(str(ASSETS / f"{name}.int8.onnx"))
    g = proto.graph
    assert not [n.name for n in g.node if n.op_type == "QuantizeLinear" and INPUT_IMAGE in n.input]
    assert boundaries_in_float(proto) == 0
    # and every product the export did not keep float still reads int8 inputs: only the stem,
    # which reads the image, runs in float
    kept_float = set(json.loads((ASSETS / f"{name}.export.json").read_text())["int8"]["kept_float"])
    inits = {t.name for t in g.initializer}
    dequantized = {n.output[0] for n in g.node if n.op_type == "DequantizeLinear"}
    float_products = [n.name for n in g.node if n.op_type in ("Conv", "Gemm", "MatMul")
                      and n.name not in kept_float and any(i and i not in dequantized | inits for i in n.input)]
    assert float_products == ["/backbone/_conv_stem/Conv"], float_products
    read = {i for n in g.node for i in n.input}
    assert all(t.name in read for t in g.initializer)  # no scale left behind by a removed pair
