"""OpenCV overlay: pixels change where the projected box lands and nowhere far from it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from runtime.geometry import project_points
from runtime.metadata import ObjectInfo
from runtime.postprocess import Pose
from viz.overlay import BOX_EDGES, draw_poses, project_segments

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
OBJ = ObjectInfo(
    obj_id=5, name="can", diameter=0.12, symmetric=False,
    bbox_min=(-0.04, -0.05, -0.03), bbox_size=(0.08, 0.10, 0.06),
)


def _Pose(obj_id: int, name: str, R: np.ndarray, t: np.ndarray, score: float = 1.0) -> Pose:
    """The runtime's own Pose, as the pipeline hands it to the visualizers."""
    return Pose(obj_id, name, np.asarray(R, float), np.asarray(t, float), None, (0.0, 0.0, 1.0),
                score)


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz]))[0]


def test_box_edges_are_the_12_edges() -> None:
    assert len(BOX_EDGES) == 12
    c = np.asarray(OBJ.corners())
    lengths = sorted(np.linalg.norm(c[a] - c[b]) for a, b in BOX_EDGES)
    assert np.allclose(lengths, [0.06] * 4 + [0.08] * 4 + [0.10] * 4)


def test_draw_changes_pixels_on_the_box_and_not_far_away() -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    pose = _Pose(5, "can", _rot(0.4, -0.3, 0.2), np.array([0.03, -0.02, 0.5]), score=0.9)
    out = draw_poses(img, [pose], K, [OBJ])
    assert out.shape == img.shape and out.dtype == np.uint8
    assert not img.any(), "input must not be modified"

    uv = project_points(np.asarray(OBJ.corners()), pose.R, pose.t, K)
    # Every projected box corner has drawn pixels right next to it.
    for u, v in uv:
        patch = out[int(v) - 2 : int(v) + 3, int(u) - 2 : int(u) + 3]
        assert patch.any(), (u, v)
    # The midpoint of every edge is drawn too (lines, not just corners).
    for a, b in BOX_EDGES:
        m = 0.5 * (uv[a] + uv[b])
        assert out[int(m[1]) - 2 : int(m[1]) + 3, int(m[0]) - 2 : int(m[0]) + 3].any()

    # Nothing is drawn outside the projected box + axes (+ the label above it), with a margin.
    axes = project_points(np.eye(3) * 0.5 * OBJ.diameter, pose.R, pose.t, K)
    pts = np.vstack([uv, axes])
    x0, y0 = pts.min(axis=0) - 4
    x1, y1 = pts.max(axis=0) + 4
    y0 -= 25  # label plate above the box
    changed = np.argwhere(out.any(axis=2))
    assert len(changed) > 200
    ys, xs = changed[:, 0], changed[:, 1]
    assert xs.min() >= x0 - 1 and ys.min() >= y0 - 1
    assert xs.max() <= x1 + 60 and ys.max() <= y1 + 1  # label text may reach right of the box
    # The axes are drawn in their colours (BGR): x red, y green, z blue, seen part way along.
    origin = project_points(np.zeros((1, 3)), pose.R, pose.t, K)[0]
    for i, channel in enumerate((2, 1, 0)):
        u, v = np.round(origin + 0.6 * (axes[i] - origin)).astype(int)
        px = out[v, u].astype(int)
        assert px[channel] > 150 and px[channel] > 2 * np.delete(px, channel).max(), (i, px)

def test_behind_camera_is_skipped_and_straddling_is_clipped() -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    behind = _Pose(5, "can", np.eye(3), np.array([0.0, 0.0, -0.5]))
    assert not draw_poses(img, [behind], K, [OBJ]).any()
    invalid = Pose(5, "can", np.full((3, 3), np.nan), np.full(3, np.nan), None, (0.0, 0.0, 1.0),
                   valid=False, reason="not a rotation")
    assert not draw_poses(img, [invalid], K, [OBJ]).any()

    # The camera centre inside the box: some corners in front, some behind.
    straddle = _Pose(5, "can", np.eye(3), np.array([0.0, 0.0, 0.01]))
    out = draw_poses(img, [straddle], K, {5: OBJ})
    assert out.shape == img.shape  # no overflow / exception on huge projections

    R, t = np.eye(3), np.array([0.0, 0.0, 0.01])
    a = np.array([[0.0, 0.0, -0.05]])
    b = np.array([[0.0, 0.0, 0.05]])
    uv, vis = project_segments(a, b, R, t, K, near=0.001)
    assert vis.all() and np.all(np.isfinite(uv))
    uv, vis = project_segments(a, a, R, t, K)
    assert not vis.any()


def test_unknown_object_is_an_error_and_grey_input_is_accepted() -> None:
    grey = np.zeros((480, 640), np.uint8)
    pose = _Pose(5, "can", np.eye(3), np.array([0.0, 0.0, 0.5]))
    out = draw_poses(grey, [pose], K, [OBJ], colour=(255, 255, 255), label=False)
    assert out.shape == (480, 640, 3) and out.any()
    with pytest.raises(ValueError, match="object id 7"):
        draw_poses(grey, [_Pose(7, "x", np.eye(3), np.array([0, 0, 0.5]))], K, [OBJ])
