"""The residual rotation's axis and angle that the error budget bins the rotation errors by."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.error_budget import residual_axis_angle
from poselectr.symmetry import axis_angle_matrix


def _rotation(axis, angle_deg: float) -> np.ndarray:
    return axis_angle_matrix(np.asarray(axis, float), np.radians(angle_deg))


@pytest.mark.parametrize("axis, angle", [([1, 0, 0], 60.0), ([0, 1, 1], 12.0), ([0, 0, 1], 180.0),
                                         ([1, 0, 1], 179.99), ([0, 1, 0], 0.0005)])
def test_axis_and_angle_are_the_residual_rotations_in_the_model_frame(axis, angle):
    R_gt = _rotation([0.3, -0.5, 0.2], 75.0)  # the residual is taken in the model frame, not the camera's
    got_axis, got_angle = residual_axis_angle(R_gt, R_gt @ _rotation(axis, angle))
    assert got_angle == pytest.approx(angle, abs=1e-3)
    if angle > 1.0:  # below that the axis is ill-defined and not used
        np.testing.assert_allclose(np.abs(got_axis), np.abs(np.asarray(axis, float) / np.linalg.norm(axis)),
                                   atol=1e-4)
