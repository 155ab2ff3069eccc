"""Postprocessing: outputs to poses, invalid outputs flagged, the SO(3) property."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from runtime.geometry import encode_translation, square_box
from runtime.postprocess import Detection, decode_outputs

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def test_site_code_decodes_to_the_pose(helpers):
    meta = helpers.make_metadata(32, (3, 7), translation="site")
    R = helpers.rotation(0.3, -1.1, 2.0)
    t = np.array([0.05, -0.03, 0.8])
    box = (300.0, 200.0, 60.0, 50.0)
    sq = square_box(*box, meta.crop_scale)
    code = np.concatenate([R.reshape(-1), encode_translation(t, K, sq, "site")])[None]
    (pose,) = decode_outputs(code, [Detection(7, box, 0.9)], sq[None], K, meta)
    assert pose.valid and pose.obj_id == 7 and pose.name == "obj_000007" and pose.score == 0.9
    np.testing.assert_allclose(pose.R, R, atol=1e-12)
    np.testing.assert_allclose(pose.t, t, atol=1e-12)
    assert pose.box == box and np.allclose(pose.crop, sq)


def test_allocentric_outputs_turn_along_the_decoded_ray(helpers):
    from runtime.geometry import encode_rotation

    R = helpers.rotation(0.3, -1.1, 2.0)
    t = np.array([0.25, -0.1, 0.7])  # well off the optical axis: the two encodings differ
    box = (500.0, 100.0, 60.0, 50.0)
    for mode in ("allocentric", "egocentric"):
        meta = helpers.make_metadata(32, (3, 7), translation="site", rotation=mode)
        sq = square_box(*box, meta.crop_scale)
        code = np.concatenate([encode_rotation(R, t, mode).reshape(-1), encode_translation(t, K, sq, "site")])[None]
        (pose,) = decode_outputs(code, [Detection(7, box, 0.9)], sq[None], K, meta)
        np.testing.assert_allclose(pose.R, R, atol=1e-9)
        np.testing.assert_allclose(pose.t, t, atol=1e-12)
    assert not np.allclose(encode_rotation(R, t, "allocentric"), R, atol=0.05)


def test_scaled_rotation_block_projects_to_the_rotation(helpers):
    meta = helpers.make_metadata(translation="absolute")
    R = helpers.rotation(1.0, 0.2, -0.4)
    noisy = 3.0 * R + 1e-3 * np.random.default_rng(0).standard_normal((3, 3))
    out = np.concatenate([noisy.reshape(-1), [0.0, 0.0, 0.5]])[None]
    (pose,) = decode_outputs(out, [Detection(1, None)], np.array([[32, 24, 64.0]]), K, meta)
    assert pose.valid
    np.testing.assert_allclose(pose.R, R, atol=1e-3)
    np.testing.assert_array_equal(pose.t, [0.0, 0.0, 0.5])


def test_non_finite_and_impossible_outputs_are_flagged(helpers):
    meta = helpers.make_metadata(translation="absolute")
    good = np.concatenate([np.eye(3).reshape(-1), [0.0, 0.0, 1.0]])
    rows = np.stack([good, good, good, good, good])
    rows[1, 4] = np.nan
    rows[2, 10] = np.inf
    rows[3, 11] = -0.2  # behind the camera
    rows[4, :9] = 0.0  # no rotation at all
    dets = [Detection(1, (0.0, 0.0, 10.0, 10.0))] * 5
    poses = decode_outputs(rows, dets, np.tile([[5.0, 5.0, 12.0]], (5, 1)), K, meta)
    assert [p.valid for p in poses] == [True, False, False, False, False]
    assert "NaN or inf" in poses[1].reason and "NaN or inf" in poses[2].reason
    assert "in front of the camera" in poses[3].reason
    assert "all zeros" in poses[4].reason
    for p in poses[1:]:
        assert np.isnan(p.R).all() and np.isnan(p.t).all()
    np.testing.assert_array_equal(poses[0].R, np.eye(3))
    # JSON output stays strict JSON: an invalid pose has null R and t
    text = json.dumps([p.to_dict() for p in poses], allow_nan=False)
    back = json.loads(text)
    assert back[1]["R"] is None and back[1]["t"] is None and "NaN" in back[1]["reason"]
    assert back[0]["t"] == [0.0, 0.0, 1.0] and back[1]["valid"] is False


@settings(max_examples=300, deadline=None)
@given(arrays(np.float32, 12, elements=st.floats(width=32, allow_nan=False, allow_infinity=False)))
def test_any_finite_output_gives_a_rotation_or_a_flag(helpers, out):
    meta = helpers.make_metadata(translation="absolute")
    (pose,) = decode_outputs(out[None], [Detection(1, None)], np.array([[32, 24, 64.0]]), K, meta)
    rot_norm = np.linalg.norm(out[:9].astype(np.float64))
    if rot_norm < 1e-12:
        assert not pose.valid and "all zeros" in pose.reason
        return
    if not out[11] > 0:
        assert not pose.valid and "in front of the camera" in pose.reason
        return
    assert pose.valid
    R = pose.R
    assert abs(np.linalg.det(R) - 1.0) < 1e-5
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)


def test_crop_geometry_is_the_ray_through_the_box_centre_and_its_size_over_f():
    from runtime.geometry import crop_geometry

    K = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    boxes = np.array([[320.0, 240.0, 90.0], [820.0, 40.0, 45.0]])
    g = crop_geometry(K, boxes)
    assert g.shape == (2, 3) and g.dtype == np.float32
    # on the optical axis the ray is (0, 0); 500 px right of it at fx 500 is x/z = 1, 200 px up at fy 400 is -0.5
    np.testing.assert_allclose(g, [[0.0, 0.0, 0.2], [1.0, -0.5, 0.1]], atol=1e-6)
    # the ray is that of the box centre: a point on it projects back onto the centre
    u, v, _ = K @ np.array([g[1, 0], g[1, 1], 1.0])
    np.testing.assert_allclose([u, v], boxes[1, :2], atol=1e-3)
    assert crop_geometry(np.broadcast_to(K, (2, 3, 3)), boxes).shape == (2, 3)


def test_correct_depth_divides_the_fitted_bias_out_along_the_ray():
    from runtime.geometry import correct_depth

    t = np.array([[0.0, 0.0, 0.8], [0.3, -0.4, 1.0], [0.3, -0.4, 1.0]])
    c = np.array([[0.02, -0.1], [0.02, -0.1], [0.0, 0.0]])
    out = correct_depth(t, c)
    # on the axis only c0 acts; at |r|^2 = 0.25 the bias is 0.02 - 0.025
    np.testing.assert_allclose(out[:, 2], [0.8 * np.exp(-0.02), np.exp(0.005), 1.0], rtol=1e-12)
    np.testing.assert_allclose(np.cross(out, t), 0.0, atol=1e-15)  # moved along its own ray only


def test_each_object_decodes_with_its_own_depth_correction(helpers):
    from dataclasses import replace

    meta = helpers.make_metadata(32, (3, 7), translation="site")
    corrected = (replace(meta.objects[0], depth_correction=(np.log(1.25), 0.0)), meta.objects[1])
    meta_c = replace(meta, objects=corrected)
    t = np.array([0.05, -0.03, 0.8])
    box = (300.0, 200.0, 60.0, 50.0)
    sq = square_box(*box, meta.crop_scale)
    code = np.concatenate([np.eye(3).reshape(-1), encode_translation(t, K, sq, "site")])[None]
    codes = np.repeat(code, 2, axis=0)
    dets = [Detection(3, box), Detection(7, box)]
    p3, p7 = decode_outputs(codes, dets, np.stack([sq, sq]), K, meta_c)
    np.testing.assert_allclose(p3.t, t / 1.25, atol=1e-12)  # object 3 reads 25% too far: corrected
    np.testing.assert_allclose(p7.t, t, atol=1e-12)  # object 7 has none
    # the correction travels in the model file's metadata; uncorrected objects write no key
    from runtime.metadata import ModelMetadata

    d = json.loads(meta_c.to_json())
    assert "depth_correction" not in d["objects"][1]
    # a corrected file is schema 2, which runtimes before the correction refuse rather than
    # decode without it; an uncorrected one stays schema 1
    assert d["schema_version"] == 2 and json.loads(meta.to_json())["schema_version"] == 1
    from runtime.metadata import MetadataError

    rolled = replace(meta, camera_roll=(-30.0, 30.0))  # the camera rolls the model was trained on
    assert json.loads(rolled.to_json())["schema_version"] == 5 and "camera_roll" not in json.loads(meta.to_json())
    assert ModelMetadata.from_json(rolled.to_json()) == rolled
    for bad in ([-200, 30], [30, -30], "all", [1]):
        with pytest.raises(MetadataError, match="incomplete or malformed"):
            ModelMetadata.from_json(json.dumps({**json.loads(rolled.to_json()), "camera_roll": bad}))
    assert ModelMetadata.from_json(meta_c.to_json()).objects == corrected
    assert meta.to_json() == replace(meta, objects=tuple(meta.objects)).to_json()


def test_a_malformed_depth_correction_is_a_metadata_error(helpers):
    import pytest

    from runtime.metadata import MetadataError, ModelMetadata

    d = json.loads(helpers.make_metadata().to_json())
    for bad in ([0.1], [0.1, "nan"], [0.1, 0.2, 0.3]):
        d["objects"][0]["depth_correction"] = bad
        with pytest.raises(MetadataError, match="depth_correction must be two finite numbers"):
            ModelMetadata.from_json(json.dumps(d))
