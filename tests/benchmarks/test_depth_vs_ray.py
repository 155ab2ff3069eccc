"""The off-axis depth analysis: the angle of a ray (the correction is `poselectr.depth_fit`'s)."""

from __future__ import annotations

import numpy as np

from benchmarks.depth_vs_ray import off_axis_deg


def test_off_axis_angle_of_rays():
    t = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, -2.0, 2.0], [0.3, 0.4, 0.5 * np.sqrt(3)]])
    np.testing.assert_allclose(off_axis_deg(t), [0.0, 45.0, 45.0, 30.0], atol=1e-9)
