"""`benchmarks.coord_pnp`: PnP from the coordinate head's targets recovers the pose they encode."""

from __future__ import annotations

import numpy as np

from benchmarks.coord_pnp import cell_centres, pnp_from_cells
from poselectr.data.coordinates import crop_model_coordinates

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _rotation(axis, deg):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _tilted_plane_targets(R, t, square, grid=16):
    """The head's targets for a tilted square plate whose centre is at t: depth rendered analytically."""
    H, W = 480, 640
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    n = R[:, 2]  # the plate's normal, camera frame; plane n . X = n . t
    z = (n @ t) / (rays @ n)
    X = rays * z[..., None]
    local = (X - t) @ R  # model frame
    ids = ((np.abs(local[..., 0]) < 0.06) & (np.abs(local[..., 1]) < 0.06)).astype(np.int32)
    return crop_model_coordinates(z * ids, ids, 1, K, R, t, square, grid)


def test_cell_centres_are_the_cells_the_targets_sample():
    c = cell_centres(np.array([100.0, 50.0, 32.0]), 4)
    assert c.shape == (16, 2)
    np.testing.assert_allclose(c[0], [88.0, 38.0])  # first row, first column
    np.testing.assert_allclose(c[1], [96.0, 38.0])  # the column moves u
    np.testing.assert_allclose(c[4], [88.0, 46.0])  # the row moves v


def test_pnp_recovers_the_pose_of_exact_targets():
    R = _rotation([1, 2, 0.5], 35)
    t = np.array([0.03, -0.02, 0.6])
    centre = K @ t / t[2]
    square = np.array([centre[0] + 3.0, centre[1] - 2.0, 170.0])
    coords, visible = _tilted_plane_targets(R, t, square)
    assert (visible >= 0.9).sum() > 60
    R0 = _rotation([0, 1, 0], 20) @ R  # 20 deg off, as a network's direct pose would be
    t0 = t + [0.01, 0.0, 0.05]
    Rp, tp, inliers = pnp_from_cells(coords, visible, square, K, R0, t0)
    np.testing.assert_array_equal(t0, t + [0.01, 0.0, 0.05])  # the caller's direct pose is untouched
    assert inliers > 60
    err = np.degrees(np.arccos(np.clip((np.trace(Rp.T @ R) - 1) / 2, -1, 1)))
    assert err < 0.5, err
    assert np.linalg.norm(tp - t) < 1.5e-3, tp - t  # the targets' nearest-pixel sampling: 0.6 mm


def test_too_few_visible_cells_keep_the_starting_pose():
    R0, t0 = np.eye(3), np.array([0.0, 0.0, 0.5])
    visible = np.zeros((16, 16))
    visible[0, :5] = 1.0
    R, t, inliers = pnp_from_cells(np.zeros((3, 16, 16)), visible, np.array([320.0, 240.0, 100.0]), K, R0, t0)
    assert inliers == 0 and R is R0 and t is t0
