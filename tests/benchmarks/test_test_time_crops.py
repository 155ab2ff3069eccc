"""`benchmarks.test_time_crops`: the pose averages it scores are the means they claim to be."""

from __future__ import annotations

import numpy as np

from benchmarks.test_time_crops import chordal_mean, mean_translation


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_chordal_mean_of_rotations_either_side_is_the_middle():
    R = chordal_mean(np.stack([_rot_z(10.0), _rot_z(30.0)]))
    np.testing.assert_allclose(R, _rot_z(20.0), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_chordal_mean_is_a_rotation_not_a_reflection():
    # the half turns about x, y and z sum to -I, whose nearest orthogonal matrix is the
    # reflection -I; the mean must come out a proper rotation (det +1) all the same
    half_turns = np.stack([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])])
    R = chordal_mean(half_turns)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_mean_translation_averages_depth_geometrically_along_the_mean_ray():
    ray = np.array([0.1, -0.05, 1.0])
    t = mean_translation(np.stack([ray * 0.5, ray * 2.0]))
    np.testing.assert_allclose(t, ray * 1.0, atol=1e-12)  # sqrt(0.5 * 2) = 1: not the 1.25 an arithmetic mean gives
