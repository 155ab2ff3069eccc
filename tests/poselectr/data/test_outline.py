"""Outline points: their projected box is the silhouette's box, at any pose, from 64 points."""

from dataclasses import replace

import numpy as np
import pytest

from poselectr.data.bop import BopReader
from poselectr.data.outline import outline_points, with_outlines
from poselectr.symmetry import axis_angle_matrix
from poselectr.synth.objects import builtin_object
from runtime.errors import PoselectrError

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _box(points, R, t):
    cam = points @ R.T + t
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return np.r_[uv.min(0), uv.max(0)]


@pytest.mark.parametrize("name", ["cone", "dumbbell", "mug"])
def test_the_outline_boxes_the_silhouette_at_any_pose(name):
    v = builtin_object(name).vertices.astype(np.float64)
    out = outline_points(v)
    assert len(out) == 64 < len(v)
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = axis_angle_matrix(rng.normal(size=3), rng.uniform(0, np.pi))
        t = np.r_[rng.uniform(-0.2, 0.2, 2), rng.uniform(0.35, 1.0)]
        full, ours = _box(v, R, t), _box(out, R, t)
        side = max(full[2] - full[0], full[3] - full[1])
        # the hull's points lie inside the silhouette, so the box only shrinks, by a little
        assert np.all(ours[:2] >= full[:2] - 1e-9) and np.all(ours[2:] <= full[2:] + 1e-9)
        assert np.abs(ours - full).max() < 0.03 * side


def test_small_and_flat_meshes_keep_their_points():
    tetra = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]], dtype=float)
    np.testing.assert_array_equal(np.sort(outline_points(tetra), axis=0), np.sort(tetra, axis=0))
    square = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.05, 0.05, 0]], dtype=float)
    assert len(outline_points(square)) == 5  # no 3D hull: all of them


def test_outlines_are_filled_from_the_bop_root_and_checked_against_it(small_bop):
    reader = BopReader(small_bop)
    fresh = tuple(reader.info(i) for i in reader.obj_ids)  # what training now writes
    assert all(0 < len(o.outline) <= 64 for o in fresh)
    for o in fresh:  # the outline lies in the object's 3D box
        p = np.asarray(o.outline)
        assert np.all(p >= np.asarray(o.bbox_min) - 1e-6)
        assert np.all(p <= np.asarray(o.bbox_min) + np.asarray(o.bbox_size) + 1e-6)
    old = tuple(replace(o, outline=()) for o in fresh)  # a checkpoint from before
    assert with_outlines(old, small_bop) == fresh
    kept = (replace(fresh[0], outline=((0.0, 0.0, 0.0),)),) + old[1:]
    assert with_outlines(kept, small_bop)[0].outline == ((0.0, 0.0, 0.0),)  # its own are kept
    with pytest.raises(PoselectrError, match="has no object 99"):
        with_outlines((replace(old[0], obj_id=99),), small_bop)
    # fit-depth on a root with some of the objects: the others stay without (and unrefined)
    partial = with_outlines((replace(old[0], obj_id=99),) + old[1:], small_bop, missing_ok=True)
    assert partial[0].outline == () and partial[1:] == fresh[1:]
    with pytest.raises(PoselectrError, match="the BOP root the model was trained on"):
        with_outlines((replace(old[0], diameter=old[0].diameter * 1.2),), small_bop)
