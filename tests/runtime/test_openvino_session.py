"""The openvino backend: the same file, metadata contract and poses as the onnxruntime one.

OpenVINO runs in child processes here: its thread pool, once loaded into the test process, made
later tests in the same process segfault.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from poselectr.cli import main
from runtime.errors import PoselectrError
from runtime.session import open_session

REPO = Path(__file__).resolve().parents[2]
ASSETS = Path(__file__).resolve().parents[2] / "poselectr" / "assets"


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """The shipped checkpoint exported to fp32 and int8 (default quantization), with its crops."""
    from poselectr.synth.generate import SplitSpec, SynthConfig, generate
    from poselectr.synth.objects import builtin_objects

    root = tmp_path_factory.mktemp("ov")
    data = root / "scenes"
    generate(data, builtin_objects(), SynthConfig(splits=(SplitSpec("train", 12, 3), SplitSpec("test", 6, 3)),
                                                  images_per_scene=12, seed=5151), workers=1, progress=False)
    fp32 = root / "edge.onnx"
    assert main(["export", "--checkpoint", str(ASSETS / "edge.pt"), "--out", str(fp32), "--dynamic-batch",
                 "--int8", "--calib", str(data), "--calib-split", "train", "--calib-samples", "36"]) == 0
    return {"fp32": fp32, "int8": root / "edge.int8.onnx", "data": data}


def _child(code: str, **paths: Path) -> dict:
    """Run `code` (which prints one JSON line) in a child interpreter with `paths` bound."""
    import subprocess
    import sys

    prelude = "import json, numpy as np\nfrom pathlib import Path\n" + "".join(
        f"{k} = Path({str(v)!r})\n" for k, v in paths.items())
    res = subprocess.run([sys.executable, "-c", prelude + CROPS + code], capture_output=True, text=True,
                         cwd=REPO, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


CROPS = """
from poselectr.evaluate import evaluation_set
from runtime.session import open_session

def crops(data, session):
    m = session.metadata
    crops = evaluation_set(data, "test", m.objects, m.input_size, m.translation, m.rotation)
    (batch,) = list(crops.batches(64))
    return batch["image"], batch["obj_index"]
"""


def test_openvino_reads_the_same_contract_and_gives_the_fp32_outputs(exported):
    r = _child("""
ort_s, ov_s = open_session(fp32), open_session(fp32, "openvino", threads=1)
images, idx = crops(data, ort_s)
try:
    ov_s.infer(images[:1], np.array([99])); refused = ""
except Exception as e:
    refused = str(e)
print(json.dumps({"same_meta": ov_s.metadata == ort_s.metadata, "providers": ov_s.providers,
                  "max_diff": float(np.abs(ov_s.infer(images, idx) - ort_s.infer(images, idx)).max()),
                  "empty": list(ov_s.infer(images[:0], idx[:0]).shape), "refused": refused}))
""", fp32=exported["fp32"], data=exported["data"])
    assert r["same_meta"] and r["providers"] == ["openvino:CPU"]
    assert r["max_diff"] < 1e-4 and r["empty"] == [0, 12]
    assert "obj_index values must lie" in r["refused"]


def test_a_dynamic_batch_file_runs_compiled_at_fixed_batch_sizes(exported):
    """A live loop runs at batch 1 on a graph compiled with that size fixed (OpenVINO's dynamic
    shapes cost 0.55 ms a call, module doc); more sizes than `STATIC_BATCHES` still run, on one
    dynamic compile, and every size gives the poses of one batch run at once."""
    r = _child("""
from runtime.openvino_session import STATIC_BATCHES
s = open_session(fp32, "openvino", threads=1)
images, idx = crops(data, s)
whole = s.infer(images, idx)
live = s._requests[1][0].model_inputs[0].get_partial_shape()
sizes = list(range(1, STATIC_BATCHES + 3))
diff = max(float(np.abs(s.infer(images[:b], idx[:b]) - whole[:b]).max()) for b in sizes)
print(json.dumps({"live_static": live.is_static, "live": str(live), "diff": diff,
                  "static": sorted(k for k in s._requests if k is not None), "dynamic": None in s._requests}))
""", fp32=exported["fp32"], data=exported["data"])
    assert r["live_static"] and r["live"].startswith("[1,3,"), r["live"]
    assert r["diff"] < 1e-4
    assert len(r["static"]) == 4 and 1 in r["static"] and r["dynamic"]


def test_openvino_int8_drifts_no_more_than_onnxruntime_int8(exported):
    """With the distilling conv kept float (the default), OpenVINO's int8 outputs are as close
    to fp32 as ONNX Runtime's; quantizing that conv made them 4.5x further (export/quantize.py)."""
    r = _child("""
ref = open_session(fp32)
images, idx = crops(data, ref)
out = ref.infer(images, idx)
print(json.dumps({"ort": float(np.abs(open_session(int8).infer(images, idx) - out).mean()),
                  "ov": float(np.abs(open_session(int8, "openvino").infer(images, idx) - out).mean())}))
""", fp32=exported["fp32"], int8=exported["int8"], data=exported["data"])
    print(f"mean |int8 - fp32| output: onnxruntime {r['ort']:.4f}, openvino {r['ov']:.4f}")
    assert r["ov"] < 1.5 * r["ort"]


def test_run_and_eval_take_the_openvino_backend(exported, tmp_path):
    import subprocess
    import sys

    data = exported["data"]
    out = tmp_path / "poses.jsonl"
    cli = [sys.executable, "-m", "poselectr.cli"]
    res = subprocess.run([*cli, "run", "--model", str(exported["int8"]), "--backend", "openvino", "--source",
                          str(data / "test" / "000000" / "rgb"), "--intrinsics", str(data / "camera.json"),
                          "--box", "1,100,100,120,120", "--no-track", "--max-frames", "2", "--json-out", str(out),
                          "-q"], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr[-2000:]
    assert [len(json.loads(line)["poses"]) for line in out.read_text().splitlines()] == [1, 1]
    runs = {}
    for backend in ("onnxruntime", "openvino"):
        res = subprocess.run([*cli, "eval", "--model", str(exported["int8"]), "--backend", backend, "--data",
                              str(data), "--out", str(tmp_path / backend)], capture_output=True, text=True, cwd=REPO)
        assert res.returncode == 0, res.stderr[-2000:]
        runs[backend] = json.loads((tmp_path / backend / "eval.json").read_text())["mean"]
    assert runs["openvino"]["n"] == runs["onnxruntime"]["n"]
    one_crop = 100 / runs["onnxruntime"]["n"]
    assert abs(runs["openvino"]["add_or_adds"] - runs["onnxruntime"]["add_or_adds"]) <= 2 * one_crop


def test_unknown_backend_is_refused():
    with pytest.raises(PoselectrError, match="unknown backend 'tensorrt'"):
        open_session(ASSETS / "edge.int8.onnx", "tensorrt")


def test_openvino_feeds_a_crop_geometry_model_its_third_input_at_every_batch_size(model_factory, helpers):
    import numpy as np

    table = np.arange(36, dtype=np.float32).reshape(3, 12)
    path = model_factory(table, helpers.make_metadata(16, (1, 2, 3), crop_geometry=True), kind="geometry")
    r = _child("""
s = open_session(path, "openvino", threads=1)
geo = np.array([[0.1, -0.2, 0.3], [0.0, 0.1, 0.2], [-0.3, 0.2, 0.1]], np.float32)
idx = np.array([0, 2, 1])
x = np.zeros((3, 3, 16, 16), np.float32)
outs = [s.infer(x[:b], idx[:b], geo[:b]) for b in (1, 3, 2)]
try:
    s.infer(x, idx); refused = ""
except Exception as e:
    refused = str(e)
print(json.dumps({"codes": [o[:, 9:].tolist() for o in outs], "rot": outs[1][:, :9].tolist(), "refused": refused}))
""", path=path)
    np.testing.assert_allclose(r["codes"][1], [[0.1, -0.2, 0.3], [0.0, 0.1, 0.2], [-0.3, 0.2, 0.1]], atol=1e-7)
    np.testing.assert_allclose(r["codes"][0], r["codes"][1][:1])
    np.testing.assert_allclose(r["codes"][2], r["codes"][1][:2])
    np.testing.assert_allclose(r["rot"], table[[0, 2, 1], :9])
    assert "crop_geometry(K, boxes)" in r["refused"]


def test_bf16_runs_the_float_operations_in_bf16_or_is_refused_where_the_cpu_has_none(exported):
    """`--precision bf16` compiles with OpenVINO's bf16 hint where the CPU computes in bf16, so
    the poses are bf16's (close to fp32's, not equal); where it cannot, a one-line refusal
    instead of a quiet fp32 run that a user would time as bf16. Both paths run on every host:
    the refusal with the CPU's capabilities hidden."""
    r = _child("""
import openvino as ov
from runtime.session import ModelLoadError
has = "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
ref = open_session(fp32, "openvino", threads=1)
images, idx = crops(data, ref)
out = {"has": has}
if has:
    s = open_session(fp32, "openvino", threads=1, precision="bf16")
    diff = np.abs(s.infer(images, idx) - ref.infer(images, idx))
    hint = lambda sess, b: sess._requests[b][0].get_compiled_model().get_property("INFERENCE_PRECISION_HINT")
    out.update(providers=s.providers, bf16=hint(s, 1) == ov.Type.bf16, fp32=hint(ref, 1) == ov.Type.f32,
               max_diff=float(diff.max()), mean_diff=float(diff.mean()))
real = ov.Core.get_property
ov.Core.get_property = lambda self, *a: [] if a[-1] == "OPTIMIZATION_CAPABILITIES" else real(self, *a)
try:
    open_session(fp32, "openvino", threads=1, precision="bf16"); out["refused"] = ""
except ModelLoadError as e:
    out["refused"] = str(e)
print(json.dumps(out))
""", fp32=exported["fp32"], data=exported["data"])
    assert "needs a CPU with bf16 arithmetic" in r["refused"] and "--precision fp32" in r["refused"]
    if r["has"]:
        assert r["providers"] == ["openvino:CPU:bf16"] and r["bf16"] and r["fp32"]
        assert 1e-4 < r["max_diff"] and r["mean_diff"] < 0.05, r


def test_bf16_is_openvinos_only():
    with pytest.raises(PoselectrError, match="--precision bf16 is OpenVINO's"):
        open_session(ASSETS / "edge.int8.onnx", precision="bf16")
    with pytest.raises(PoselectrError, match="precision must be one of fp32, bf16"):
        open_session(ASSETS / "edge.int8.onnx", "openvino", precision="fp16")
