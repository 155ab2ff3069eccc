"""The openvino backend: the same file, metadata contract and poses as the onnxruntime one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from poselectr.cli import main
from runtime.errors import PoselectrError
from runtime.session import open_session

ASSETS = Path(__file__).resolve().parents[2] / "poselectr" / "assets"


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """The shipped checkpoint exported to fp32 and int8 (default quantization), with its crops."""
    from poselectr.data.objects import builtin_objects
    from poselectr.data.synth import SplitSpec, SynthConfig, generate

    root = tmp_path_factory.mktemp("ov")
    data = root / "scenes"
    generate(data, builtin_objects(), SynthConfig(splits=(SplitSpec("train", 12, 3), SplitSpec("test", 6, 3)),
                                                  images_per_scene=12, seed=5151), workers=1, progress=False)
    fp32 = root / "edge.onnx"
    assert main(["export", "--checkpoint", str(ASSETS / "edge.pt"), "--out", str(fp32), "--dynamic-batch",
                 "--int8", "--calib", str(data), "--calib-split", "train", "--calib-samples", "36"]) == 0
    return {"fp32": fp32, "int8": root / "edge.int8.onnx", "data": data}


def _crops(data: Path, session):
    from poselectr.commands.common import eval_dataset
    from poselectr.train import iterate

    m = session.metadata
    ds = eval_dataset(data, "test", [o.obj_id for o in m.objects], m.input_size, m.translation)
    (batch,) = list(iterate(ds, 64))
    return batch["image"], batch["obj_index"]


def test_openvino_reads_the_same_contract_and_gives_the_fp32_outputs(exported):
    ort_s = open_session(exported["fp32"])
    ov_s = open_session(exported["fp32"], "openvino", threads=1)
    assert ov_s.metadata == ort_s.metadata and ov_s.providers == ["openvino:CPU"]
    images, idx = _crops(exported["data"], ort_s)
    assert np.abs(ov_s.infer(images, idx) - ort_s.infer(images, idx)).max() < 1e-4
    assert ov_s.infer(images[:0], idx[:0]).shape == (0, 12)
    with pytest.raises(PoselectrError, match="obj_index values must lie"):
        ov_s.infer(images[:1], np.array([99]))


def test_openvino_int8_drifts_no_more_than_onnxruntime_int8(exported):
    """With the distilling conv kept float (the default), OpenVINO's int8 outputs are as close
    to fp32 as ONNX Runtime's; quantizing that conv made them 4.5x further (export/quantize.py)."""
    ref = open_session(exported["fp32"])
    images, idx = _crops(exported["data"], ref)
    fp32 = ref.infer(images, idx)
    ort_err = np.abs(open_session(exported["int8"]).infer(images, idx) - fp32).mean()
    ov_err = np.abs(open_session(exported["int8"], "openvino").infer(images, idx) - fp32).mean()
    print(f"mean |int8 - fp32| output: onnxruntime {ort_err:.4f}, openvino {ov_err:.4f}")
    assert ov_err < 1.5 * ort_err


def test_run_and_eval_take_the_openvino_backend(exported, tmp_path):
    data = exported["data"]
    out = tmp_path / "poses.jsonl"
    assert main(["run", "--model", str(exported["int8"]), "--backend", "openvino", "--source",
                 str(data / "test" / "000000" / "rgb"), "--intrinsics", str(data / "camera.json"),
                 "--box", "1,100,100,120,120", "--no-track", "--max-frames", "2", "--json-out", str(out), "-q"]) == 0
    assert [len(json.loads(line)["poses"]) for line in out.read_text().splitlines()] == [1, 1]
    runs = {}
    for backend in ("onnxruntime", "openvino"):
        assert main(["eval", "--model", str(exported["int8"]), "--backend", backend, "--data", str(data),
                     "--out", str(tmp_path / backend)]) == 0
        runs[backend] = json.loads((tmp_path / backend / "eval.json").read_text())["mean"]
    assert runs["openvino"]["n"] == runs["onnxruntime"]["n"]
    assert abs(runs["openvino"]["add_or_adds"] - runs["onnxruntime"]["add_or_adds"]) <= 100 / runs["onnxruntime"]["n"] * 2


def test_unknown_backend_is_refused():
    with pytest.raises(PoselectrError, match="unknown backend 'tensorrt'"):
        open_session(ASSETS / "edge.int8.onnx", "tensorrt")
