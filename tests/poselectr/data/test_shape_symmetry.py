"""The shape's own turns, and the painted points the paint check compares (`poselectr.data.shape_symmetry`)."""

from __future__ import annotations

import numpy as np
import trimesh

from poselectr.data.shape_symmetry import mesh_spins, paint_points


def _angles_about(spins: np.ndarray, axis: np.ndarray) -> list[float]:
    out = []
    for S in spins:
        np.testing.assert_allclose(S @ axis, axis, atol=1e-6)  # turns about `axis`
        out.append(round(float(np.degrees(np.arccos(np.clip((np.trace(S) - 1) / 2, -1, 1))))))
    return sorted(out)


def test_a_cylinder_turns_about_its_axis_and_a_box_only_flips():
    spins = mesh_spins(trimesh.creation.cylinder(radius=0.03, height=0.2, sections=64), continuous_only=True)
    assert len(spins) == 23
    assert _angles_about(spins, np.array([0.0, 0.0, 1.0])) == sorted([min(d, 360 - d) for d in range(15, 360, 15)])
    box = trimesh.creation.box((0.3, 0.2, 0.1))
    assert len(mesh_spins(box, continuous_only=True)) == 0
    flips = mesh_spins(box)
    assert len(flips) == 3
    assert all(abs(np.trace(S) + 1) < 1e-6 for S in flips)  # the three half turns
    # a cone off its centre: still about the axis through the model's origin, not the centroid
    cone = trimesh.creation.cone(radius=0.04, height=0.1, sections=64)
    assert len(mesh_spins(cone, continuous_only=True)) == 23


def test_paint_points_carry_the_faces_colour_and_normal():
    mesh = trimesh.creation.box((0.1, 0.1, 0.1))
    colours = np.tile([10, 20, 30, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours)
    p = paint_points(mesh, n=200)
    assert p.shape[1] == 9 and 150 <= len(p) <= 200
    np.testing.assert_allclose(p[:, 6:9], np.tile([10.0, 20.0, 30.0], (len(p), 1)))
    np.testing.assert_allclose(np.linalg.norm(p[:, 3:6], axis=1), 1.0, atol=1e-9)
    # each point lies on the face its normal belongs to: the face's plane is |x| = 0.05 along it
    np.testing.assert_allclose(np.abs((p[:, :3] * p[:, 3:6]).sum(axis=1)), 0.05, atol=1e-9)


