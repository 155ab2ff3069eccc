"""The off-axis depth correction: fitted per object, held out by image, robust to failures."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from poselectr import depth_fit
from poselectr.evaluate import PoseRecord
from runtime.metadata import ObjectInfo

OBJECTS = tuple(ObjectInfo(i, f"o{i}", 0.1, False, (-0.05,) * 3, (0.1,) * 3) for i in (1, 2))


def _records(rng, bias, n=400, failures=0.0):
    """Records of objects 1 and 2 whose depth is off by exp(bias(obj, |r|^2) + noise); a fraction
    `failures` of them are off by a factor of 1.5 instead."""
    out = []
    for k in range(n):
        t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), 1.0]) * rng.uniform(0.4, 1.0)
        obj = 1 + k % 2
        r2 = (t[0] ** 2 + t[1] ** 2) / t[2] ** 2
        scale = 1.5 if rng.uniform() < failures else np.exp(bias(obj, r2) + rng.normal(0, 1e-3))
        out.append(PoseRecord(obj_id=obj, scene_id=0, im_id=k // 2, R_est=np.eye(3), t_est=t * scale,
                              R_gt=np.eye(3), t_gt=t))
    return out


def _abs_log_error(records, truth):
    return np.abs(depth_fit.log_depth_error([r.t_est for r in records], [r.t_gt for r in truth]))


def test_each_objects_ray_bias_is_fitted_and_its_failures_do_not_steer_it():
    rng = np.random.default_rng(0)
    records = _records(rng, lambda obj, r2: (0.02 - 0.1 * r2) if obj == 1 else (-0.01 + 0.05 * r2),
                       failures=0.1)
    o1, o2 = depth_fit.fit_objects(records, OBJECTS)
    np.testing.assert_allclose(o1.depth_correction, (0.02, -0.1), atol=5e-3)
    np.testing.assert_allclose(o2.depth_correction, (-0.01, 0.05), atol=5e-3)
    # least squares over every crop is pulled by the 50% failures
    e = depth_fit.log_depth_error([r.t_est for r in records], [r.t_gt for r in records])
    m = np.array([r.obj_id == 1 for r in records])
    coef, *_ = np.linalg.lstsq(depth_fit.ray_regressors(np.array([r.t_est for r in records])[m]), e[m], rcond=None)
    assert abs(coef[0] - 0.02) > 0.01


def test_the_cross_fitted_correction_removes_the_bias_on_images_it_never_saw():
    rng = np.random.default_rng(1)
    records = _records(rng, lambda obj, r2: (0.02 - 0.1 * r2) if obj == 1 else (-0.01 + 0.05 * r2))
    fixed = depth_fit.cross_fitted(records, OBJECTS)
    assert np.median(_abs_log_error(records, records)) > 0.01
    assert np.median(_abs_log_error(fixed, records)) < 2e-3  # the noise is left
    assert [r.im_id for r in fixed] == [r.im_id for r in records]  # in order
    # moved along its own ray, rotation untouched
    np.testing.assert_allclose(np.cross(fixed[1].t_est, records[1].t_est), 0.0, atol=1e-12)
    assert fixed[1].R_est is records[1].R_est
    # a depth error that does not follow the ray is not corrected
    flat = _records(rng, lambda obj, r2: 0.0)
    for o in depth_fit.fit_objects(flat, OBJECTS):
        np.testing.assert_allclose(o.depth_correction, (0.0, 0.0), atol=5e-3)


def test_an_object_with_too_few_good_crops_is_left_uncorrected():
    rng = np.random.default_rng(2)
    records = [r for r in _records(rng, lambda obj, r2: 0.05) if r.obj_id == 1 or r.im_id < 5]
    o1, o2 = depth_fit.fit_objects(records, OBJECTS)
    assert o1.depth_correction and o2.depth_correction == ()
    assert depth_fit.fit_objects(records, OBJECTS, max_abs_log_error=0.01)[0].depth_correction == ()
    # applying the objects back: object 2 keeps its depth exactly
    out = depth_fit.apply(records, (o1, o2))
    assert all(np.array_equal(a.t_est, r.t_est) for a, r in zip(out, records) if r.obj_id == 2)
    assert depth_fit.apply([], (o1, o2)) == []
    assert replace(o1, depth_correction=()).depth_correction == ()
