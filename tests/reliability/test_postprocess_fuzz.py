"""Property-based fuzzing of postprocessing in both translation modes: any finite output gives a
rotation (det +1, orthonormal to 1e-5) or a flag saying why not; a non-finite output is reported,
never returned as a pose, and never spoils the other rows of its batch."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from runtime.geometry import decode_translation
from runtime.metadata import ModelMetadata, ObjectInfo
from runtime.postprocess import Detection, decode_outputs

OBJ = ObjectInfo(1, "block", 0.1, False, (-0.05,) * 3, (0.1,) * 3)
META = {mode: ModelMetadata(input_size=32, objects=(OBJ,), translation=mode)
        for mode in ("site", "absolute")}

cameras = st.builds(
    lambda fx, fy, cx, cy: np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
    st.floats(1.0, 5000.0), st.floats(1.0, 5000.0), st.floats(-100, 2000), st.floats(-100, 2000))
squares = st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(1e-3, 1e5))
# what a session returns (float32, any finite value) and what a caller might pass (float64)
finite32 = arrays(np.float32, 12, elements=st.floats(width=32, allow_nan=False, allow_infinity=False))
finite64 = arrays(np.float64, 12, elements=st.floats(allow_nan=False, allow_infinity=False))


def _decode(rows, sq, K, mode):
    rows = np.atleast_2d(rows)
    return decode_outputs(rows, [Detection(1, (0.0, 0.0, 10.0, 10.0))] * len(rows),
                          np.tile(np.asarray(sq, dtype=np.float64), (len(rows), 1)), K, META[mode])


def _norm(v) -> float:
    with np.errstate(over="ignore"):  # float64 extremes overflow the sum of squares to inf
        return float(np.linalg.norm(np.asarray(v, dtype=np.float64)))


def _check(pose, out, sq, K, mode):
    out = np.asarray(out, dtype=np.float64)
    if pose.valid:
        R = pose.R
        assert abs(np.linalg.det(R) - 1.0) < 1e-5
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert np.all(np.isfinite(pose.t)) and pose.t[2] > 0
        assert pose.reason == ""
        return
    # invalid: nothing that could be mistaken for a measurement, and a reason that fits
    assert np.isnan(pose.R).all() and np.isnan(pose.t).all() and pose.reason
    with np.errstate(all="ignore"):
        t = decode_translation(out[9:], K, np.asarray(sq, dtype=np.float64), mode)
    if "all zeros" in pose.reason:
        assert _norm(out[:9]) < 1e-12
    elif "overflows" in pose.reason:
        assert not np.all(np.isfinite(t))
    else:
        assert "in front of the camera" in pose.reason
        assert np.all(np.isfinite(t)) and not t[2] > 0


@settings(max_examples=400, deadline=None)
@given(out=st.one_of(finite32, finite64), sq=squares, K=cameras,
       mode=st.sampled_from(["site", "absolute"]))
def test_any_finite_output_is_a_rotation_or_a_stated_flag(out, sq, K, mode):
    with np.errstate(all="ignore"):  # overflow to inf is the point of some cases
        (pose,) = _decode(out, sq, K, mode)
    _check(pose, out, sq, K, mode)
    if _norm(out[:9]) >= 1e-12 and out[11] > 0 and mode == "absolute":
        assert pose.valid  # the rotation block never makes a finite output invalid


@settings(max_examples=300, deadline=None)
@given(good=finite32, bad=arrays(np.float64, 12, elements=st.floats(allow_nan=True)),
       where=st.lists(st.integers(0, 11), min_size=1, max_size=12),
       poison=st.sampled_from([np.nan, np.inf, -np.inf]), sq=squares, K=cameras,
       mode=st.sampled_from(["site", "absolute"]))
def test_non_finite_output_is_reported_and_spoils_nothing_else(good, bad, where, poison, sq, K,
                                                                mode):
    bad = bad.copy()
    bad[where] = poison
    with np.errstate(all="ignore"):
        alone = _decode(good, sq, K, mode)[0]
        first, second, third = _decode(np.stack([good, bad, good]), sq, K, mode)
    assert not second.valid and "NaN or inf" in second.reason
    assert np.isnan(second.R).all() and np.isnan(second.t).all()
    d = second.to_dict()
    assert d["R"] is None and d["t"] is None and d["valid"] is False
    for p in (first, third):
        assert p.valid == alone.valid and p.reason == alone.reason
        np.testing.assert_array_equal(p.R, alone.R)
        np.testing.assert_array_equal(p.t, alone.t)


CORRECTED = ModelMetadata(input_size=32, objects=(ObjectInfo(1, "block", 0.1, False, (-0.05,) * 3, (0.1,) * 3,
                                                             depth_correction=(0.02, -0.1)),), translation="site")


@settings(max_examples=300, deadline=None)
@given(out=st.one_of(finite32, finite64), sq=squares, K=cameras)
def test_a_depth_corrected_model_still_gives_a_pose_in_front_of_the_camera_or_a_flag(out, sq, K):
    with np.errstate(all="ignore"):
        (pose,) = decode_outputs(np.atleast_2d(out), [Detection(1, (0.0, 0.0, 10.0, 10.0))],
                                 np.asarray(sq, dtype=np.float64)[None], K, CORRECTED)
        (plain,) = _decode(out, sq, K, "site")
    if pose.valid:
        assert np.all(np.isfinite(pose.t)) and pose.t[2] > 0 and pose.reason == ""
        # along the uncorrected pose's ray: x/z and y/z agree (cross-multiplied: z may be tiny)
        with np.errstate(all="ignore"):
            np.testing.assert_allclose(pose.t[:2] * plain.t[2], plain.t[:2] * pose.t[2], rtol=1e-9)
    else:
        assert np.isnan(pose.t).all() and pose.reason
