"""Pose metrics (ADD, ADD-S, accuracy, AUC, BOP csv): ADD-S by scipy's k-d tree and, without
scipy (the device install), by the exact brute force, which must agree."""

import sys

import numpy as np
import pytest

from runtime import metrics


def _points(n=500, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3)) * 0.05


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.fixture(params=["kdtree", "brute"])
def nn_search(request, monkeypatch):
    """Run a test with scipy's k-d tree, and again as if scipy were not installed."""
    if request.param == "brute":
        monkeypatch.setitem(sys.modules, "scipy.spatial", None)  # import now raises ImportError
    else:
        pytest.importorskip("scipy.spatial")
    return request.param


def _random_pose(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q), rng.normal(size=3) * 0.02 + [0.0, 0.0, 0.6]


def test_identity_pose_gives_zero(nn_search):
    p, R, t = _points(), np.eye(3), np.array([0.0, 0.0, 0.5])
    assert metrics.add(R, t, R, t, p) == 0.0
    assert metrics.add_s(R, t, R, t, p) == pytest.approx(0.0, abs=1e-12)


def test_pure_translation_gives_its_length():
    p, R, t = _points(), np.eye(3), np.array([0.0, 0.0, 0.5])
    d = np.array([0.003, -0.004, 0.0])
    assert metrics.add(R, t + d, R, t, p) == pytest.approx(0.005)


def test_symmetric_object_rotated_by_its_symmetry(nn_search):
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
    monkeypatch.setitem(sys.modules, "scipy.spatial", None)
    monkeypatch.setattr(metrics, "_NN_CHUNK_ELEMENTS", 1000)  # many chunks
    assert metrics.add_s(R1, t1, np.eye(3), [0, 0, 0.5], p) == pytest.approx(brute, rel=1e-9)


def test_add_s_kdtree_equals_brute_force(monkeypatch):
    spatial = pytest.importorskip("scipy.spatial")
    built = []

    class Spy(spatial.cKDTree):
        def __init__(self, data, *args, **kwargs):
            built.append(np.array(data))
            super().__init__(data, *args, **kwargs)

    rng = np.random.default_rng(3)
    cases = []
    for n in (1, 2, 8, 500, 1200):
        p = _points(n, seed=n)
        cases.append((*_random_pose(rng), *_random_pose(rng), p))
        # near the truth, where errors are small and nearest neighbours nearly tie
        R, t = _random_pose(rng)
        cases.append((R @ _rot_z(0.5), t + 1e-4, R, t, p))
    monkeypatch.setattr(spatial, "cKDTree", Spy)
    tree = [metrics.add_s(*c) for c in cases]
    assert len(built) == len(cases)  # the k-d tree answered, built on the estimated points
    for (R_est, t_est, *_, p), data in zip(cases, built):
        np.testing.assert_array_equal(data, metrics.transform(p, R_est, t_est))
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "scipy.spatial", None)
        brute = [metrics.add_s(*c) for c in cases]
    assert len(built) == len(cases)  # and the brute force ran without it
    np.testing.assert_allclose(tree, brute, rtol=0, atol=1e-9)
    for (R_est, t_est, R_gt, t_gt, p), e in zip(cases, tree):  # and both are the definition
        est, gt = metrics.transform(p, R_est, t_est), metrics.transform(p, R_gt, t_gt)
        assert e == pytest.approx(np.linalg.norm(gt[:, None] - est[None], axis=2).min(1).mean(),
                                  rel=1e-12, abs=1e-15)


def test_add_s_is_not_add(nn_search):
    """ADD-S matches each ground-truth point to its nearest estimated point, not to its own image
    (ADD), and not each estimated point to its nearest ground-truth point (the reverse)."""
    rng = np.random.default_rng(5)
    # a dense cluster and a few outliers: the two directions of nearest neighbours differ
    p = np.concatenate([rng.normal(size=(400, 3)) * 0.01, rng.normal(size=(20, 3)) * 0.08])
    R, t = _random_pose(rng)
    R_est, t_est = R @ _rot_z(8), t + [0.004, 0.0, -0.002]
    e_add, e_adds = metrics.add(R_est, t_est, R, t, p), metrics.add_s(R_est, t_est, R, t, p)
    assert e_adds < 0.8 * e_add
    est, gt = metrics.transform(p, R_est, t_est), metrics.transform(p, R, t)
    d = np.linalg.norm(gt[:, None] - est[None], axis=2)  # (ground truth, estimate)
    assert e_adds == pytest.approx(d.min(axis=1).mean(), rel=1e-12)
    assert d.min(axis=0).mean() != pytest.approx(e_adds, rel=1e-3)  # the reverse is 0.6 % off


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
