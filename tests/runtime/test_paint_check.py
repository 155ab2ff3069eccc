"""The paint check: of an object's spins about its axis of revolution, the one whose paint
matches the crop replaces the network's rotation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from runtime import paint_check as pc
from runtime.metrics import rotation_error_deg

SIZE = 160
K_CROP = np.array([[600.0, 0.0, 80.0], [0.0, 600.0, 80.0], [0.0, 0.0, 1.0]])


def rx(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def painted_bar(n: int = 800, seed: int = 0) -> np.ndarray:
    """(n, 9) a 200 x 50 mm cylinder about x: red on its +z quarter, white on +y, grey elsewhere."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.1, 0.1, n)
    a = rng.uniform(0, 2 * np.pi, n)
    normals = np.stack([np.zeros(n), np.cos(a), np.sin(a)], axis=1)
    points = np.stack([x, 0.025 * np.cos(a), 0.025 * np.sin(a)], axis=1)
    rgb = np.tile([120.0, 120.0, 120.0], (n, 1))
    rgb[normals[:, 2] > 0.7] = (220, 20, 20)
    rgb[normals[:, 1] > 0.7] = (250, 250, 250)
    return np.concatenate([points, normals, rgb], axis=1)


def render(paint: np.ndarray, R: np.ndarray, t: np.ndarray, background: float = 0.3) -> np.ndarray:
    """(3, S, S) float crop: the paint splatted far to near, normalised like the network's input."""
    cam = paint[:, :3] @ R.T + t
    facing = np.einsum("ij,ij->i", paint[:, 3:6] @ R.T, cam) < 0
    uvw = cam @ K_CROP.T
    uv = uvw[:, :2] / uvw[:, 2:]
    img = np.full((SIZE, SIZE, 3), background * 255, np.float32)
    for i in np.argsort(-cam[:, 2]):
        if facing[i]:
            cv2.circle(img, tuple(int(round(v)) for v in uv[i]), 3, tuple(float(c) for c in paint[i, 6:9]), -1)
    return ((img / 255.0 - 0.45) / 0.225).transpose(2, 0, 1)


SPINS = np.array([rx(d) for d in range(15, 360, 15)])
R_TRUE = np.array([[np.cos(0.4), 0, np.sin(0.4)], [0, 1, 0], [-np.sin(0.4), 0, np.cos(0.4)]]) @ rx(210)
# the bar across the view (model x near camera x), turned 23 deg out of the image plane
T = np.array([0.0, 0.0, 0.5])


@pytest.mark.parametrize("spin_off", [45.0, 90.0, 180.0, 285.0])
def test_best_spin_recovers_the_spin_the_paint_shows(spin_off):
    paint = painted_bar()
    crop = render(paint, R_TRUE, T)
    R, k = pc.best_spin(crop, K_CROP, R_TRUE @ rx(spin_off), T, paint, SPINS, 0.004)
    assert k >= 0
    assert rotation_error_deg(R, R_TRUE) < 1.0


def test_right_spin_is_kept():
    paint = painted_bar()
    R, k = pc.best_spin(render(paint, R_TRUE, T), K_CROP, R_TRUE, T, paint, SPINS, 0.004)
    assert k == -1 and np.array_equal(R, R_TRUE)


def test_crop_without_paint_keeps_the_estimate():
    paint = painted_bar()
    flat = np.zeros((3, SIZE, SIZE))
    R_est = R_TRUE @ rx(90)
    R, k = pc.best_spin(flat, K_CROP, R_est, T, paint, SPINS, 0.004)
    assert k == -1 and np.array_equal(R, R_est)


def test_margin_guards_the_estimate():
    paint = painted_bar()
    crop = render(paint, R_TRUE, T)
    R_est = R_TRUE @ rx(90)
    scores = pc.paint_agreement(crop, K_CROP, np.array([R_est, R_TRUE]), T, paint, 0.004)
    gain = scores[1] - scores[0]
    assert gain > 0.1
    _, k = pc.best_spin(crop, K_CROP, R_est, T, paint, SPINS, 0.004, margin=gain + 0.01)
    assert k == -1


def test_object_out_of_the_crop_scores_minus_one():
    paint = painted_bar()
    far_off = np.array([5.0, 0.0, 0.5])
    assert pc.paint_agreement(np.ones((3, SIZE, SIZE)), K_CROP, R_TRUE[None], far_off, paint, 0.004)[0] == -1.0


def test_visible_points_hides_what_is_behind_a_nearer_point():
    z = np.array([[1.0, 1.2, 1.2, 1.0]])
    uv = np.array([[[10.0, 10.0], [10.5, 10.5], [60.0, 10.0], [200.0, 10.0]]])  # the last off the crop
    seen = pc.visible_points(z, np.ones((1, 4), bool), uv, SIZE, 0.01)
    assert seen.tolist() == [[True, False, True, False]]
    assert not pc.visible_points(z, np.zeros((1, 4), bool), uv, SIZE, 0.01).any()  # facing away


def test_facing_is_decided_in_the_camera_frame():
    # a point with its normal toward -z in the model, turned half round x: now faces away
    paint = np.array([[0.0, 0.0, -0.01, 0.0, 0.0, -1.0, 255.0, 0.0, 0.0]] * pc.MIN_POINTS)
    paint[:, 0] = np.linspace(-0.02, 0.02, pc.MIN_POINTS)
    paint[:, 7] = np.linspace(0.0, 255.0, pc.MIN_POINTS)  # paint that varies, so it correlates
    crop = np.random.default_rng(0).random((3, SIZE, SIZE))
    t = np.array([0.0, 0.0, 0.5])
    scores = pc.paint_agreement(crop, K_CROP, np.array([np.eye(3), rx(180)]), t, paint, 0.004)
    assert scores[0] > -1.0 and scores[1] == -1.0


def test_rotated_matches_per_rotation_products():
    rng = np.random.default_rng(1)
    pts, R = rng.normal(size=(7, 3)), rng.normal(size=(4, 3, 3))
    np.testing.assert_allclose(pc._rotated(pts, R), np.stack([pts @ r.T for r in R]), atol=1e-12)


def test_crop_camera_maps_the_box_onto_the_crop():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    Kc = pc.crop_camera(K, np.array([400.0, 300.0, 80.0]), SIZE)
    corner = Kc @ np.linalg.solve(K, np.array([360.0, 260.0, 1.0]))  # the box's top-left corner
    np.testing.assert_allclose(corner[:2] / corner[2], [0.0, 0.0], atol=1e-9)


def test_resolve_batch_checks_only_objects_with_spins_and_finite_rows():
    from runtime.metadata import ObjectInfo

    paint = painted_bar()
    bar = ObjectInfo(9, "bar", 0.2, False, (-0.1, -0.025, -0.025), (0.2, 0.05, 0.05),
                     paint=tuple(map(tuple, paint.tolist())), spins=tuple(tuple(s.ravel()) for s in SPINS))
    plain = ObjectInfo(1, "plain", 0.2, False, (-0.1, -0.025, -0.025), (0.2, 0.05, 0.05))
    crop = render(paint, R_TRUE, T)
    R_est = R_TRUE @ rx(90)
    R = np.array([R_est, R_est, np.full((3, 3), np.nan)])
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    square = np.array([320.0 - 80, 240.0 - 80, SIZE])  # K_CROP's crop of this frame
    out, chosen = pc.resolve_batch(R, np.tile(T, (3, 1)), [9, 1, 9], np.stack([crop] * 3), K,
                                   np.tile(square + [80, 80, 0], (3, 1)), [bar, plain])
    assert rotation_error_deg(out[0], R_TRUE) < 1.0 and chosen[0] >= 0
    assert np.array_equal(out[1], R_est) and chosen[1] == -1
    assert chosen[2] == -1 and np.isnan(out[2]).all()


def test_agreement_ignores_the_light_level_and_colour_cast():
    paint = painted_bar()
    crop = render(paint, R_TRUE, T)
    # a strong cast: the channels' gains 4x apart, and offsets
    cast = crop * np.array([1.0, 0.5, 0.25])[:, None, None] + np.array([0.9, -0.4, 0.3])[:, None, None]
    poses = np.array([R_TRUE, R_TRUE @ rx(90), R_TRUE @ rx(200)])
    a = pc.paint_agreement(crop, K_CROP, poses, T, paint, 0.004)
    b = pc.paint_agreement(cast, K_CROP, poses, T, paint, 0.004)
    np.testing.assert_allclose(a, b, atol=1e-5)  # a channel with flat paint correlates 0 +- rounding
    assert a[0] > a[1] + 0.1 and a[0] > a[2] + 0.1


def test_paint_check_travels_in_the_metadata_as_schema_4_and_bad_values_are_refused():
    import json
    from dataclasses import replace

    from runtime.metadata import MetadataError, ModelMetadata, ObjectInfo

    paint = tuple(map(tuple, painted_bar(40).tolist()))
    spins = tuple(tuple(s.ravel().tolist()) for s in SPINS)
    obj = ObjectInfo(9, "bar", 0.2, False, (-0.1, -0.025, -0.025), (0.2, 0.05, 0.05), paint=paint, spins=spins)
    meta = ModelMetadata(input_size=64, objects=(obj,))
    d = json.loads(meta.to_json())
    assert d["schema_version"] == 4 and ModelMetadata.from_json(meta.to_json()) == meta
    plain = json.loads(replace(meta, objects=(replace(obj, paint=(), spins=()),)).to_json())
    assert plain["schema_version"] == 1 and "paint" not in plain["objects"][0]
    for key, bad, phrase in (("spins", [[1.0] * 9], "spins must be rotations"),
                             ("spins", [[1.0] * 4], "spins must be rows of 9"),
                             ("paint", [[0.0] * 8], "paint must be rows of 9"),
                             ("paint", "abc", "paint must be rows of 9"),
                             ("spins", [], "paint and spins come together")):
        broken = json.loads(meta.to_json())
        broken["objects"][0][key] = bad
        with pytest.raises(MetadataError, match=f"object 9: {phrase}.*fit-depth --paint-check"):
            ModelMetadata.from_json(json.dumps(broken))


def test_decode_outputs_runs_the_check_only_when_given_the_crops():
    from runtime.metadata import ModelMetadata, ObjectInfo
    from runtime.postprocess import Detection, decode_outputs

    paint = painted_bar()
    obj = ObjectInfo(9, "bar", 0.2, False, (-0.1, -0.025, -0.025), (0.2, 0.05, 0.05),
                     paint=tuple(map(tuple, paint.tolist())), spins=tuple(tuple(s.ravel()) for s in SPINS))
    meta = ModelMetadata(input_size=SIZE, objects=(obj,), translation="absolute", rotation="egocentric")
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    squares = np.array([[320.0, 240.0, SIZE]])  # the frame's crop whose camera is K_CROP
    R_est = R_TRUE @ rx(120)
    raw = np.concatenate([R_est.ravel(), T])[None]
    crop = render(paint, R_TRUE, T)[None]
    checked = decode_outputs(raw, [Detection(9, None)], squares, K, meta, crops=crop)[0]
    assert rotation_error_deg(checked.R, R_TRUE) < 1.0
    unchecked = decode_outputs(raw, [Detection(9, None)], squares, K, meta)[0]
    assert rotation_error_deg(unchecked.R, R_est) < 1e-6


def test_crop_camera_projects_where_the_runtime_crop_puts_a_pixel():
    from runtime.preprocess import crop

    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    frame = np.zeros((480, 640), np.float32)
    frame[300, 371] = 1.0  # a frame pixel, inside a 90-px box cut to 128 px (scale 1.42)
    square = np.array([350.0, 280.0, 90.0])
    out = crop(frame, square, 128)
    row, col = np.unravel_index(np.argmax(out), out.shape)
    Kc = pc.crop_camera(K, square, 128)
    p = Kc @ np.linalg.solve(K, np.array([371.0, 300.0, 1.0]))
    assert abs(p[0] / p[2] - col) <= 1.0 and abs(p[1] / p[2] - row) <= 1.0


def _reference_agreement(crop, K, R, t, paint, tol):
    """One pose at a time, the slow and plain way."""
    out = []
    size = crop.shape[-1]
    for Rm in R:
        cam = np.array([Rm @ p + t for p in paint[:, :3]])
        normals = np.array([Rm @ n for n in paint[:, 3:6]])
        uv = np.array([(K @ c)[:2] / (K @ c)[2] for c in cam])
        ok = np.array([n @ c / np.linalg.norm(c) < -pc.FACING_COS for n, c in zip(normals, cam)])
        ok &= np.all((uv >= 0) & (uv <= size - 1), axis=1)
        nearest = {}
        for i in np.flatnonzero(ok):
            cell = tuple((uv[i] // pc.CELL_PX).astype(int))
            nearest[cell] = min(nearest.get(cell, np.inf), cam[i, 2])
        seen = [i for i in np.flatnonzero(ok) if cam[i, 2] <= nearest[tuple((uv[i] // pc.CELL_PX).astype(int))] + tol]
        if len(seen) < pc.MIN_POINTS:
            out.append(-1.0)
            continue
        px = np.clip(np.round(uv[seen]), 0, size - 1).astype(int)
        o = np.array([crop[:, y, x] for x, y in px])
        e = paint[seen, 6:9]
        o, e = o - o.mean(axis=0), e - e.mean(axis=0)
        out.append(float(np.mean([o[:, c] @ e[:, c] / np.sqrt((o[:, c] @ o[:, c]) * (e[:, c] @ e[:, c]) + 1e-12)
                                  for c in range(3)])))
    return np.array(out)


def test_agreement_matches_a_plain_per_pose_computation():
    rng = np.random.default_rng(3)
    paint = painted_bar(300)
    crop = render(paint, R_TRUE, T) + 0.1 * rng.normal(size=(3, SIZE, SIZE))
    R = []
    for _ in range(6):  # turns that are not their own inverse, off the image plane
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        R.append(np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                           [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                           [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]))
    R = np.array([R_TRUE, *R])
    t = np.array([0.01, -0.02, 0.45])
    np.testing.assert_allclose(pc.paint_agreement(crop, K_CROP, R, t, paint, 0.004),
                               _reference_agreement(crop, K_CROP, R, t, paint, 0.004), atol=1e-5)


def test_decode_outputs_refuses_crops_of_another_shape_and_reads_bgr_crops_as_rgb():
    from dataclasses import replace

    from runtime.metadata import ModelMetadata, ObjectInfo
    from runtime.postprocess import Detection, decode_outputs

    paint = painted_bar()
    # red on +z, blue on -z: read in the wrong channel order, the bar looks half a turn round
    paint[:, 6:9] = 120.0
    paint[paint[:, 5] > 0.7, 6:9] = (220, 20, 20)
    paint[paint[:, 5] < -0.7, 6:9] = (20, 20, 220)
    obj = ObjectInfo(9, "bar", 0.2, False, (-0.1, -0.025, -0.025), (0.2, 0.05, 0.05),
                     paint=tuple(map(tuple, paint.tolist())), spins=tuple(tuple(s.ravel()) for s in SPINS))
    meta = ModelMetadata(input_size=SIZE, objects=(obj,), translation="absolute", rotation="egocentric")
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    squares = np.array([[320.0, 240.0, SIZE]])
    R_est = R_TRUE @ rx(120)
    raw = np.concatenate([R_est.ravel(), T])[None]
    crop = render(paint, R_TRUE, T)[None]
    rgb = decode_outputs(raw, [Detection(9, None)], squares, K, meta, crops=crop)[0]
    assert rotation_error_deg(rgb.R, R_TRUE) < 1.0
    with pytest.raises(ValueError, match=r"need \(1, 3, 160, 160\) crops"):
        decode_outputs(raw, [Detection(9, None)], squares, K, meta, crops=crop.transpose(0, 2, 3, 1))
    bgr = replace(meta, colour="BGR")
    pose = decode_outputs(raw, [Detection(9, None)], squares, K, bgr, crops=crop[:, ::-1])[0]
    assert rotation_error_deg(pose.R, R_TRUE) < 1.0


def test_grazing_points_are_left_out():
    # points facing the camera at 70 deg from the ray (cos 0.34): near the silhouette a pixel
    # mixes the paint with the background, so they do not count; at 45 deg they do
    n = pc.MIN_POINTS
    paint = np.zeros((n, 9))
    paint[:, 0] = np.linspace(-0.02, 0.02, n)
    paint[:, 7] = np.linspace(0.0, 255.0, n)
    crop = np.random.default_rng(0).random((3, SIZE, SIZE))
    t = np.array([0.0, 0.0, 0.5])
    for deg, seen in ((70.0, False), (45.0, True)):
        paint[:, 3:6] = [0.0, np.sin(np.deg2rad(deg)), -np.cos(np.deg2rad(deg))]
        score = pc.paint_agreement(crop, K_CROP, np.eye(3)[None], t, paint, 0.004)[0]
        assert bool(score > -1.0) is seen, deg
