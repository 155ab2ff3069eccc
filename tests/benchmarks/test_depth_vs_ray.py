"""The off-axis depth analysis: angles, and a held-out per-object correction that finds a ray bias."""

from __future__ import annotations

import numpy as np

from benchmarks.depth_vs_ray import corrected, held_out_correction, log_depth_error, off_axis_deg
from poselectr.evaluate import PoseRecord


def _records(rng, bias, n=400):
    """Records of two objects whose depth is off by exp(bias(obj, ray) + noise), rotation exact."""
    out = []
    for k in range(n):
        t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), 1.0]) * rng.uniform(0.4, 1.0)
        obj = 1 + k % 2
        r2 = (t[0] ** 2 + t[1] ** 2) / t[2] ** 2
        t_est = t * np.exp(bias(obj, r2) + rng.normal(0, 1e-3))
        out.append(PoseRecord(obj_id=obj, scene_id=0, im_id=k // 2, R_est=np.eye(3), t_est=t_est,
                              R_gt=np.eye(3), t_gt=t))
    return out


def test_off_axis_angle_of_rays():
    t = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, -2.0, 2.0], [0.3, 0.4, 0.5 * np.sqrt(3)]])
    np.testing.assert_allclose(off_axis_deg(t), [0.0, 45.0, 45.0, 30.0], atol=1e-9)


def test_a_per_object_ray_bias_fitted_on_even_images_is_removed_on_the_odd_ones():
    rng = np.random.default_rng(0)
    records = _records(rng, lambda obj, r2: (0.02 - 0.1 * r2) if obj == 1 else (-0.01 + 0.05 * r2))
    fit = np.array([r.im_id % 2 == 0 for r in records])
    corr = held_out_correction(records, fit)
    before, after = log_depth_error(records), log_depth_error(corrected(records, corr))
    assert np.median(np.abs(before[~fit])) > 0.01
    assert np.median(np.abs(after[~fit])) < 2e-3  # the noise is left
    # the correction moves the estimate along its own ray
    r = corrected(records, corr)[1]
    np.testing.assert_allclose(np.cross(r.t_est, records[1].t_est), 0.0, atol=1e-12)


def test_a_depth_error_that_does_not_follow_the_ray_is_not_corrected():
    rng = np.random.default_rng(1)
    records = _records(rng, lambda obj, r2: 0.0)
    fit = np.array([r.im_id % 2 == 0 for r in records])
    assert np.abs(held_out_correction(records, fit)).max() < 1e-3
