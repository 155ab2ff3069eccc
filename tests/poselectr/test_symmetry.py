"""Symmetry transforms as bop_toolkit enumerates them, and that they really map the objects onto
themselves."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from poselectr.symmetry import symmetry_transforms
from poselectr.synth.objects import builtin_objects


def test_counts_identity_first_and_rotations():
    R, t = symmetry_transforms([(np.array([0, 0, 1.0]), np.zeros(3))], [np.diag([1.0, -1, -1, 1])],
                               continuous_steps=8)
    assert R.shape == (16, 3, 3) and t.shape == (16, 3)
    np.testing.assert_allclose(R[0], np.eye(3))
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.repeat(np.eye(3)[None], 16, 0), atol=1e-12)
    assert len({tuple(np.round(r, 6).ravel()) for r in R}) == 16  # all distinct


def test_continuous_axis_through_an_offset_keeps_the_axis_fixed():
    off = np.array([0.0, 0.02, 0.0])
    R, t = symmetry_transforms([(np.array([0, 0, 1.0]), off)], [], continuous_steps=6)
    on_axis = off + np.array([0, 0, 0.05])
    np.testing.assert_allclose(R @ on_axis + t, np.repeat(on_axis[None], 6, 0), atol=1e-12)


@pytest.mark.parametrize("name", ["can", "cone", "pyramid"])
def test_builtin_symmetries_map_the_mesh_onto_itself(name):
    obj = builtin_objects([name])[0]
    R, t = symmetry_transforms([(np.asarray(s["axis"]), np.asarray(s["offset"]))
                                for s in obj.symmetries_continuous], obj.symmetries_discrete)
    assert len(R) > 1
    v = obj.vertices.astype(np.float64)
    tree = cKDTree(v)
    for Rs, ts in zip(R, t):
        dist, _ = tree.query(v @ Rs.T + ts)
        assert dist.max() < 0.05 * obj.diameter
