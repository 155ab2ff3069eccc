import numpy as np
import pytest

from poselectr import metrics
from poselectr.geometry import project_to_so3
from runtime.geometry import project_to_so3 as np_project_to_so3


def _points(n=500, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)) * 0.05


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_identity_pose_gives_zero():
    p, R, t = _points(), np.eye(3), np.array([0.0, 0.0, 0.5])
    assert metrics.add(R, t, R, t, p) == 0.0
    assert metrics.add_s(R, t, R, t, p) == pytest.approx(0.0, abs=1e-7)


def test_pure_translation_gives_its_length():
    p, R, t = _points(), np.eye(3), np.array([0.0, 0.0, 0.5])
    d = np.array([0.003, -0.004, 0.0])
    assert metrics.add(R, t + d, R, t, p) == pytest.approx(0.005)


def test_symmetric_object_rotated_by_its_symmetry():
    # A ring of points symmetric under 90-degree turns about z.
    ang = np.radians(np.arange(0, 360, 10))
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1) * 0.05
    t = np.array([0, 0, 0.6])
    R = _rot_z(90)
    assert metrics.add_s(R, t, np.eye(3), t, ring) == pytest.approx(0.0, abs=1e-7)
    assert metrics.add(R, t, np.eye(3), t, ring) > 0.05


def test_add_s_chunked_equals_brute_force(monkeypatch):
    p = _points(300)
    R1, t1 = _rot_z(7), np.array([0.01, 0, 0.5])
    est, gt = metrics.transform(p, R1, t1), metrics.transform(p, np.eye(3), [0, 0, 0.5])
    brute = np.linalg.norm(gt[:, None] - est[None], axis=2).min(1).mean()
    monkeypatch.setattr(metrics, "_NN_CHUNK_ELEMENTS", 1000)  # many chunks
    assert metrics.add_s(R1, t1, np.eye(3), [0, 0, 0.5], p) == pytest.approx(brute, rel=1e-9)


def test_accuracy_threshold_is_inclusive():
    assert metrics.accuracy([0.01, 0.0100001, 0.02], diameter=0.1) == pytest.approx(1 / 3)
    assert metrics.accuracy([0.1], diameter=1.0, k=0.1) == 1.0


def test_rotation_and_translation_errors():
    assert metrics.rotation_error_deg(_rot_z(30), np.eye(3)) == pytest.approx(30)
    assert metrics.translation_error([0, 0, 1], [0, 0, 0.99]) == pytest.approx(0.01)


def test_auc_on_known_errors():
    assert metrics.auc([0.0] * 5) == pytest.approx(1.0, abs=1e-3)
    assert metrics.auc([0.2] * 5) == 0.0
    assert metrics.auc([0.05]) == pytest.approx(0.5, abs=2e-3)


def test_bop_csv(tmp_path):
    # A rotation that is not its own transpose: BOP wants R row-major (R[0, 1] = -1 second).
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    metrics.write_bop_csv(tmp_path / "r.csv", [
        {"scene_id": 1, "im_id": 2, "obj_id": 3, "R": R, "t": [0.1, 0, 0.5], "score": 0.5}])
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    fields = lines[1].split(",")
    assert fields[:4] == ["1", "2", "3", "0.5000"]
    np.testing.assert_allclose(np.array(fields[4].split(), float).reshape(3, 3), R)
    assert fields[5] == "100.0000 0.0000 500.0000"


def test_so3_projection_torch_matches_numpy():
    import torch

    m = np.random.default_rng(1).normal(size=(16, 9))
    R = project_to_so3(torch.from_numpy(m)).numpy()
    np.testing.assert_allclose(R, np_project_to_so3(m), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
