"""The runtime runs from the device dependencies alone: numpy, opencv, onnxruntime, stdlib.

Two checks: a subprocess in which torch, onnx, trimesh, rerun and the other project packages
cannot be imported loads a model and runs the whole pipeline and the CLI; and a scan of every
import statement under runtime/ (an import hidden in a rarely used branch would slip past the
subprocess).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from runtime.geometry import encode_translation, square_box
from runtime.intrinsics import CameraIntrinsics
from runtime.ros_camera import save_ros_yaml

REPO = Path(__file__).resolve().parents[2]
BLOCKED = ["torch", "torchvision", "onnx", "onnxsim", "trimesh", "rerun", "yaml",
           "poselectr", "export", "viz", "calibration", "bench", "benchmarks"]
ALLOWED_THIRD_PARTY = {"numpy", "cv2", "onnxruntime", "runtime"}

SCRIPT = r"""
import sys
BLOCKED = {blocked!r}
for name in BLOCKED:
    sys.modules[name] = None  # `import name` now raises ModuleNotFoundError, as if not installed

import argparse, json
import numpy as np
from runtime.geometry import encode_translation, square_box
from runtime.intrinsics import CameraIntrinsics
from runtime.pipeline import PosePipeline
from runtime.session import PoseSession
from runtime.sources import open_source
from runtime.commands import run as cli

model, folder, out = sys.argv[1:4]
session = PoseSession(model)
K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
pipe = PosePipeline(session, CameraIntrinsics(K=K, dist=[-0.1, 0.01, 0, 0], width=640, height=480))
results = []
with open_source(folder) as src:
    for frame in src:
        (pose,) = pipe.process(frame, [(1, (380.0, 180.0, 80.0, 70.0))])
        results.append({{"R": pose.R.tolist(), "t": pose.t.tolist(), "valid": pose.valid}})
p = argparse.ArgumentParser()
cli.add_arguments(p)
rc = cli.run(p.parse_args(["--model", model, "--source", folder, "--box", "1,380,180,80,70",
                           "--intrinsics", sys.argv[4], "--json-out", out, "-q"]))
leaked = sorted(m for m, v in sys.modules.items() if v is not None and m.split(".")[0] in BLOCKED)
print(json.dumps({{"poses": results, "rc": rc, "leaked": leaked, "stats": pipe.stats.summary()}}))
"""


def test_runtime_runs_without_torch_onnx_trimesh_rerun(tmp_path, helpers):
    meta = helpers.make_metadata(32, (1,), translation="site")
    R, t = helpers.rotation(0.1, 0.7, -0.3), np.array([0.02, 0.01, 0.6])
    sq = square_box(380.0, 180.0, 80.0, 70.0, meta.crop_scale)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])

    code = np.concatenate([R.ravel(), encode_translation(t, K, sq)])[None]
    model = helpers.build_model(tmp_path / "m.onnx", code, meta)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((480, 640, 3), 50 * i, np.uint8))
    cam = tmp_path / "ost.yaml"
    save_ros_yaml(CameraIntrinsics(K=K, dist=[-0.1, 0.01, 0, 0], width=640, height=480), cam)
    out = tmp_path / "poses.jsonl"

    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT.format(blocked=BLOCKED), str(model), str(folder), str(out), str(cam)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["leaked"] == [] and result["rc"] == 0
    assert len(result["poses"]) == 2
    for pose in result["poses"]:
        assert pose["valid"]
        np.testing.assert_allclose(pose["R"], R, atol=1e-6)
        np.testing.assert_allclose(pose["t"], t, atol=1e-6)
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 2
    np.testing.assert_allclose(lines[0]["poses"][0]["t"], t, atol=1e-6)
    # the CLI tracked from the box (runtime/tracking.py runs without torch too): frame 1 was
    # cropped where frame 0's pose put the object, not at the given box
    assert lines[1]["tracks"][0]["obj_id"] == 1 and lines[1]["poses"][0]["box"] != [380, 180, 80, 70]


# The one optional engine: imported inside OpenVinoSession only, which open_session loads lazily,
# so the base install (numpy, OpenCV, ONNX Runtime) never needs it. scipy: imported inside
# metrics.add_s for its k-d tree, which falls back to an exact numpy search without it.
# onnx: model_file reads metadata through it when installed (export machines), else through
# an onnxruntime session.
OPTIONAL_BACKENDS = {"openvino_session.py": ("openvino",), "metrics.py": ("scipy",),
                     "model_file.py": ("onnx",)}


def _imports(path: Path) -> list[tuple[str, int]]:
    """(top-level module, line) for every absolute import anywhere in a file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(a.name.split(".")[0], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module.split(".")[0], node.lineno))
    return found


def test_runtime_imports_only_device_dependencies():
    files = sorted((REPO / "runtime").rglob("*.py"))
    assert len(files) >= 9
    bad = []
    for f in files:
        for module, line in _imports(f):
            if module in sys.stdlib_module_names or module == "__future__":
                continue
            if module not in ALLOWED_THIRD_PARTY and module not in OPTIONAL_BACKENDS.get(f.name, ()):
                bad.append(f"{f.name}:{line} imports {module}")
    assert bad == [], "runtime/ must only use numpy, cv2, onnxruntime and the standard library"
    # viz is reached only through importlib, inside run.run, for --rerun/--show/--save-video
    cli_text = (REPO / "runtime" / "commands" / "run.py").read_text()
    assert '_import_viz("viz.rerun_log"' in cli_text and '_import_viz("viz.overlay"' in cli_text


def test_cli_module_import_is_light():
    # `poselectr --help` imports every subcommand's module: runtime.commands.run must not pull in
    # numpy, opencv or onnxruntime at import time
    proc = subprocess.run(
        [sys.executable, "-c", "import sys, runtime.commands.run; "
         "print(sorted(m for m in ('numpy', 'cv2', 'onnxruntime') if m in sys.modules))"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
