"""The deployed runtime on aarch64 (emulated by qemu user mode): same poses as the host's.

The emulated interpreter comes from scripts/aarch64_env.sh (built once, cached; .ci/run installs
qemu-user-static). On the same crops fp32 must agree with the host to within 0.01 mm / 0.01 deg:
the same graph in float arithmetic. int8 kernels differ between x86-64 and ARM, so its drift is
measured and printed, and held to the 1 mm mean / 1 point gate users would ship with. (With int8
GEMM weights, x86-64 CPUs without VNNI saturate and the gap read 9 mm; the shipped files have the
portable uint8 GEMM weights that every CPU multiplies exactly.)
(End to end, OpenCV's warpAffine also differs by one grey level in a few pixels per crop, which
moved fp32 poses by up to 0.11 mm; fp32 end to end is not run here, at ~15 s a crop emulated.)
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from poselectr.cli import main

REPO = Path(__file__).resolve().parents[2]
ASSETS = REPO / "poselectr" / "assets"


@pytest.fixture(scope="module")
def arm_python() -> Path:
    from export.emulated import emulated_python

    return emulated_python("aarch64")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    """6 held-out 640x480 images of the built-ins, 3 objects each (a seed no training used)."""
    from poselectr.synth.generate import SplitSpec, SynthConfig, generate
    from poselectr.synth.objects import builtin_objects

    root = tmp_path_factory.mktemp("arm_scenes")
    generate(root, builtin_objects(), SynthConfig(splits=(SplitSpec("test", 6, 3),), images_per_scene=6,
                                                  seed=4242), workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def parity_scenes(tmp_path_factory) -> Path:
    """70 held-out images, 210 crops: enough for `parity --target`'s default 200, where one crop
    that flips moves the accuracy by 0.5 points (at 18 crops by 5.6, past the 1-point gate)."""
    from poselectr.synth.generate import SplitSpec, SynthConfig, generate
    from poselectr.synth.objects import builtin_objects

    root = tmp_path_factory.mktemp("arm_parity_scenes")
    generate(root, builtin_objects(), SynthConfig(splits=(SplitSpec("test", 70, 3),), images_per_scene=70,
                                                  seed=4343), workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """The shipped int8 file and the shipped checkpoint exported to fp32."""
    fp32 = tmp_path_factory.mktemp("arm_fp32") / "edge.onnx"
    assert main(["export", "--checkpoint", str(ASSETS / "edge.pt"), "--out", str(fp32)]) == 0
    return {"fp32": fp32, "int8": ASSETS / "edge.int8.onnx"}


def _run(python: list[str], model: Path, frames: Path, boxes: Path, camera: Path, out: Path) -> list[dict]:
    cmd = [*python, "-m", "poselectr.cli", "run", "--model", str(model), "--source", str(frames),
           "--boxes", str(boxes), "--intrinsics", str(camera), "--no-track", "--threads", "1",
           "--json-out", str(out), "-q"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return [json.loads(line) for line in out.read_text().splitlines()]


def _pose_gaps(a: list[dict], b: list[dict]) -> tuple[float, float]:
    """Largest translation [mm] and rotation [deg] difference between two runs' poses."""
    from runtime.metrics import rotation_error_deg

    dt, dr = 0.0, 0.0
    for fa, fb in zip(a, b, strict=True):
        assert [p["obj_id"] for p in fa["poses"]] == [p["obj_id"] for p in fb["poses"]]
        for pa, pb in zip(fa["poses"], fb["poses"]):
            assert pa["valid"] and pb["valid"] and pa["crop"] == pb["crop"]
            dt = max(dt, 1000.0 * float(np.linalg.norm(np.subtract(pa["t"], pb["t"]))))
            dr = max(dr, rotation_error_deg(np.array(pa["R"]), np.array(pb["R"])))
    return dt, dr


def test_runtime_on_aarch64_gives_the_hosts_int8_poses(arm_python, scenes, models, tmp_path):
    """The runtime's own path end to end (image folder, OpenCV preprocessing, session, poses)."""
    from poselectr.data.bop import BopReader

    frames = scenes / "test" / "000000" / "rgb"
    reader = BopReader(scenes)
    boxes = {}
    for inst in reader.instances("test"):
        boxes.setdefault(str(inst.im_id), []).append(
            {"obj_id": inst.obj_id, "bbox": [float(v) for v in inst.bbox_visib]})
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    camera = scenes / "camera.json"
    host = _run([sys.executable], models["int8"], frames, tmp_path / "boxes.json", camera, tmp_path / "host.jsonl")
    arm = _run([str(arm_python)], models["int8"], frames, tmp_path / "boxes.json", camera, tmp_path / "arm.jsonl")
    assert len(host) == 6 and sum(len(f["poses"]) for f in host) == len(reader.instances("test"))
    dt, dr = _pose_gaps(host, arm)
    print(f"aarch64 vs host, int8 end to end: max |dt| {dt:.3f} mm, max rotation {dr:.3f} deg")
    assert 0.0 < dt < 10.0  # the int8 kernels differ (never bit-equal here), by millimetres at most


def test_fp32_kernels_on_aarch64_equal_the_hosts(arm_python, scenes, models):
    """Same crops in, the same poses out to 0.01 mm / 0.01 deg: float arithmetic on both CPUs.
    (Float kernels run ~15 s a crop under qemu: three crops.)"""
    from export.emulated import emulated_outputs
    from poselectr.evaluate import evaluation_set
    from runtime.geometry import decode_pose
    from runtime.metrics import rotation_error_deg
    from runtime.session import PoseSession

    sess = PoseSession(models["fp32"], threads=1)
    meta = sess.metadata
    crops = evaluation_set(scenes, "test", meta.objects, meta.input_size, meta.translation, meta.rotation)
    (b,) = list(crops.batches(3, limit=3))
    arm, facts = emulated_outputs(models["fp32"], b["image"], b["obj_index"])
    assert facts["machine"] == "aarch64"
    poses = [decode_pose(out, b["K"], b["box"], meta.translation, meta.rotation)
             for out in (sess.infer(b["image"], b["obj_index"]), arm)]
    (R0, t0), (R1, t1) = poses
    assert np.abs(t0 - t1).max() * 1000.0 < 0.01
    assert max(rotation_error_deg(a, c) for a, c in zip(R0, R1)) < 0.01


def test_parity_target_aarch64_scores_the_int8_file_against_the_host(arm_python, parity_scenes, models,
                                                                     tmp_path):
    """The command as users run it (200 crops). The shipped file read 0.47 mm and -0.4 points on
    an AVX2 host; the Dec 17 file, with int8 GEMM weights, 8.96 mm there."""
    from export.commands.parity import TARGET_DEFAULT_CROPS

    out = tmp_path / "arm_parity"
    rc = main(["parity", "--target", "aarch64", "--int8", str(models["int8"]),
               "--data", str(parity_scenes), "--split", "test", "--out", str(out)])
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["machines"]["target"] == "aarch64" and report["onnxruntime"]["target"] == "1.27.0"
    assert report["n"] == TARGET_DEFAULT_CROPS
    int8 = report["models"]["edge.int8.onnx"]["backends"]["aarch64:edge.int8.onnx"]
    drift = int8["drift"]["all"]["add_mm_mean"]
    print(f"aarch64 int8 vs host int8: mean ADD drift {drift:.3f} mm, accuracy change "
          f"{int8['accuracy_change']:+.1f} points over {report['n']} crops")
    assert 0.0 < drift  # the kernels differ: a check that saw no difference compared nothing
    assert rc == 0 and report["passed"], report["models"]["edge.int8.onnx"]["gates"]
    assert "not device timings" in out.with_suffix(".md").read_text()


def test_unknown_target_is_refused_in_one_line():
    from export.emulated import emulated_python
    from runtime.errors import PoselectrError

    with pytest.raises(PoselectrError, match="unknown target 'riscv'"):
        emulated_python("riscv")
