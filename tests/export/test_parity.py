"""The parity suite's arithmetic: drift against the reference backend and the gates that fail a
model, on predictors with known errors (no ONNX needed)."""

from pathlib import Path

import numpy as np
import pytest

from export.parity import Gates, drift, run_parity
from poselectr.evaluate import PoseRecord
from runtime.geometry import encode_rotation, encode_translation
from runtime.metadata import ObjectInfo

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
OBJECTS = [ObjectInfo(1, "box", 0.1, False, (-0.05,) * 3, (0.1,) * 3)]
POINTS = {1: np.random.default_rng(0).uniform(-0.05, 0.05, size=(300, 3))}


def test_drift_of_a_known_offset():
    t = np.array([0.0, 0.0, 0.6])
    ref = [PoseRecord(1, 0, i, np.eye(3), t, np.eye(3), t) for i in range(4)]
    off = [PoseRecord(1, 0, i, np.eye(3), t + [0.001, 0, 0], np.eye(3), t) for i in range(4)]
    d = drift(ref, off, POINTS)["all"]
    assert d["add_mm_mean"] == pytest.approx(1.0) and d["trans_mm_max"] == pytest.approx(1.0)
    assert d["rot_deg_max"] == pytest.approx(0.0, abs=1e-6) and d["n"] == 4
    assert drift(ref, ref, POINTS)["all"]["add_mm_max"] == 0.0
    with pytest.raises(ValueError, match="different instances"):
        drift(ref, off[::-1], POINTS)


def _batches(n=10):
    rng = np.random.default_rng(1)
    t = np.c_[rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.5, 0.8, n)]
    box = np.c_[rng.uniform(250, 400, n), rng.uniform(200, 300, n), np.full(n, 100.0)]
    code = encode_translation(t, np.repeat(K[None], n, 0), box, "site")
    rot = encode_rotation(np.repeat(np.eye(3)[None], n, 0), t, "allocentric").reshape(n, 9)
    exact = np.c_[rot, code].astype(np.float32)
    batch = {"image": np.zeros((n, 3, 8, 8), np.float32), "obj_index": np.zeros(n, np.int64),
             "obj_id": np.ones(n, np.int64), "K": np.repeat(K[None], n, 0), "box": box,
             "R": np.repeat(np.eye(3)[None], n, 0), "t": t, "scene_id": np.zeros(n, np.int64),
             "im_id": np.arange(n)}
    return batch, exact


def test_gates_pass_a_faithful_backend_and_fail_a_drifting_one():
    batch, exact = _batches()
    deeper = exact.copy()
    deeper[:, 11] *= 1.05  # 5% deeper: 25-40 mm, beyond 0.1 d = 10 mm
    backends = {"pytorch": lambda im, ix, g: exact, "onnx_fp32": lambda im, ix, g: exact,
                "onnx_int8:m.int8.onnx": lambda im, ix, g: deeper}
    report = run_parity(backends, lambda: [batch], "site", OBJECTS, POINTS,
                        Gates(max_add_drop=1.0, max_drift_mm=0.01), rotation="allocentric")
    b = report["backends"]
    assert b["pytorch"]["mean_accuracy"] == 100.0
    assert b["onnx_fp32"]["drift"]["all"]["add_mm_max"] < 1e-3 and b["onnx_fp32"]["accuracy_change"] == 0
    assert b["onnx_int8:m.int8.onnx"]["accuracy_change"] == -100.0
    assert b["onnx_int8:m.int8.onnx"]["flips"]["lost"] == len(exact) and b["onnx_fp32"]["flips"]["lost"] == 0
    assert b["onnx_int8:m.int8.onnx"]["drift"]["all"]["add_mm_mean"] > 20
    assert not report["passed"]
    assert report["gates"] == {"onnx_fp32: accuracy drop <= 1.0 pts": True,
                               "onnx_fp32: mean ADD drift <= 0.01 mm": True,
                               "onnx_int8:m.int8.onnx: accuracy drop <= 1.0 pts": False}
    # the fp32 drift gate bites the fp32 backend too
    report = run_parity({"pytorch": lambda im, ix, g: exact, "onnx_fp32": lambda im, ix, g: deeper},
                        lambda: [batch], "site", OBJECTS, POINTS, Gates(max_drift_mm=0.01),
                        rotation="allocentric")
    assert not report["passed"]
    # ... but not the fp32 file run in bf16 (`--precision bf16`): like int8, it is gated on accuracy
    report = run_parity({"pytorch": lambda im, ix, g: exact, "openvino_bf16_onnx_fp32": lambda im, ix, g: deeper},
                        lambda: [batch], "site", OBJECTS, POINTS, Gates(max_drift_mm=0.01),
                        rotation="allocentric")
    assert report["passed"] and report["gates"] == {}


def test_flips_count_both_ways_and_bound_the_change():
    from types import SimpleNamespace

    from export.parity import flips

    objects = [SimpleNamespace(obj_id=1, diameter=0.1), SimpleNamespace(obj_id=2, diameter=0.2)]
    ref = {"errors": {1: [0.005, 0.005, 0.02, 0.02], 2: [0.01] * 4}}
    other = {"errors": {1: [0.02, 0.005, 0.005, 0.02], 2: [0.03, 0.03, 0.01, 0.01]}}
    f = flips(ref, other, objects)
    assert (f["lost"], f["gained"]) == (3, 1)
    # per object: net 0 and -1/2; variances (2/4 - 0) / 4 and (2/4 - 1/4) / 4; mean over 2 objects
    half = 100 * 1.96 * np.sqrt(0.125 + 0.0625) / 2
    np.testing.assert_allclose(f["change_ci95"], [-25 - half, -25 + half])
    same = flips(ref, ref, objects)
    assert (same["lost"], same["gained"], same["change_ci95"]) == (0, 0, [0.0, 0.0])


def test_int8_files_with_one_name_get_a_row_each():
    """One export per calibration method writes `edge.int8.onnx` in each folder: the report must
    keep a row per file (a dict keyed by file name kept only the last one)."""
    from export.commands.parity import file_labels

    paths = [Path("runs/minmax/edge.int8.onnx"), Path("runs/entropy/edge.int8.onnx"), Path("x/other.onnx")]
    labels = file_labels(paths)
    assert len(set(labels)) == 3
    assert labels == ["runs/minmax/edge.int8.onnx", "runs/entropy/edge.int8.onnx", "other.onnx"]
    assert file_labels([Path("a/edge.int8.onnx")]) == ["edge.int8.onnx"]
