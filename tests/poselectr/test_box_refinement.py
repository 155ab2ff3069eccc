"""Fitting the box refinement's bias on validation poses (`poselectr.box_refinement`)."""

from dataclasses import replace

import numpy as np

from poselectr import box_refinement
from poselectr.evaluate import PoseRecord
from runtime.box_fit import projected_extent
from runtime.metadata import ObjectInfo

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
OUTLINE = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.03, 0.03) for z in (-0.02, 0.02)])
OBJ = ObjectInfo(1, "box", 0.12, False, (-0.05, -0.03, -0.02), (0.1, 0.06, 0.04),
                 outline=tuple(map(tuple, OUTLINE)))


def _records(n: int, bias: float, seed: int = 0, z_error: float = 0.03) -> list[PoseRecord]:
    """Poses whose boxes are drawn as if the object sat e^bias further (a rasterisation's bias),
    estimated with a depth off by up to `z_error`."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.4, 0.9)])
        u0, u1, v0, v1 = projected_extent(R, t * np.exp(bias), OUTLINE, K)
        box = np.array([u0 + 0.5, v0 + 0.5, u1 - u0, v1 - v0])
        est = t * (1 + rng.uniform(-z_error, z_error))
        out.append(PoseRecord(1, 0, i, R, est, R, t, K=K, det_box=box, frame_size=np.array([640, 480])))
    return out


def test_the_bias_of_the_box_fits_is_fitted_and_divided_out():
    records = _records(60, bias=0.02)
    (fitted,) = box_refinement.fit_objects(records, (OBJ,), weight=1.0)
    assert fitted.box_fit[0] == 1.0
    np.testing.assert_allclose(fitted.box_fit[1], 0.02, atol=1e-6)
    refined = box_refinement.apply(records, (fitted,))
    err = [np.linalg.norm(r.t_est - r.t_gt) for r in refined]
    assert max(err) < 1e-6  # every estimate's 3% depth error gone
    # held out: the fit on one half of the images serves the other
    held = box_refinement.cross_fitted(records, (OBJ,), weight=1.0)
    assert max(np.linalg.norm(r.t_est - r.t_gt) for r in held) < 1e-6


def test_objects_without_an_outline_or_enough_fits_are_left_unrefined():
    records = _records(60, bias=0.02)
    bare = replace(OBJ, outline=())
    assert box_refinement.fit_objects(records, (bare,))[0].box_fit == ()
    assert box_refinement.fit_objects(records[:10], (OBJ,))[0].box_fit == ()  # under MIN_CROPS
    # fits further than max_abs_log_error from the truth are failures, not the bias
    assert box_refinement.fit_objects(_records(60, bias=0.2), (OBJ,))[0].box_fit == ()
    # records without a box (an online batch) have no fit
    unboxed = [replace(r, det_box=None) for r in records]
    assert np.isnan(box_refinement.box_fits(unboxed, (OBJ,))).all()
