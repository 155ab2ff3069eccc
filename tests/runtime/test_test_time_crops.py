"""Test-time crops: shifted and turned squares, the averaged pose, and the decoders and pipeline using them."""

import numpy as np
import pytest

from runtime.errors import PoselectrError
from runtime.geometry import crop_matrix, decode_translation, encode_rotation, encode_translation, project_points
from runtime.pipeline import PosePipeline
from runtime.postprocess import Detection, decode_outputs
from runtime.preprocess import crop
from runtime.session import PoseSession
from runtime.sources import Frame
from runtime.test_time_crops import (
    PATTERNS,
    check_count,
    check_turns,
    combine_poses,
    crop_angles,
    shifted_squares,
    unturn,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _turn_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_shifted_squares_follow_each_square_nominal_first():
    squares = np.array([[100.0, 80.0, 50.0], [300.0, 200.0, 120.0]])
    out = shifted_squares(squares, 5)
    assert out.shape == (10, 3)
    for b, sq in enumerate(squares):
        group = out[b * 5:(b + 1) * 5]
        np.testing.assert_allclose(group[0], sq)  # the nominal crop first
        np.testing.assert_allclose(group[:, 2], sq[2])  # same side
        np.testing.assert_allclose(group[:, :2] - sq[:2], np.array(PATTERNS[5])[:, :2] * sq[2])
    np.testing.assert_allclose(shifted_squares(squares, 1), squares)
    np.testing.assert_allclose(shifted_squares(squares, 4), np.repeat(squares, 4, axis=0))  # turns keep the box
    np.testing.assert_allclose(crop_angles(4), np.deg2rad([0.0, 90.0, 180.0, -90.0]))
    np.testing.assert_allclose(crop_angles(5), 0.0)
    for bad in (3, 5.0, True, "5"):
        with pytest.raises(PoselectrError, match=r"test-time crops \(--test-time-crops\) must be one of 1, 4, 5"):
            check_count(bad)


POINTS = np.array([[0.03, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.05], [-0.02, -0.03, 0.01]])


@pytest.mark.parametrize("centre, tol", [((320.0, 240.0), 1e-9), ((420.0, 170.0), 2.0)])
def test_a_turned_crop_shows_what_a_camera_rolled_about_its_ray_sees(helpers, centre, tol):
    """The object seen in a crop turned by a lands where the plain crop puts the object under
    Q(a) times its pose (Q the roll about the crop's ray): exactly on the optical axis, within 2
    crop pixels (of 128) at 14 deg off it, where perspective stretches the object radially and
    the turn carries that stretch across (a roll the other way is 100 px off). So a pose read
    off the turned crop is Q times the frame's, and `unturn` takes Q back off."""
    R, t = helpers.rotation(0.4, -0.2, 0.7), np.r_[(np.array(centre) - K[:2, 2]) / 500.0 * 0.6, 0.6]
    square = np.array([*centre, 80.0])
    rolled_poses = []
    for k, a in enumerate(crop_angles(4)):
        seen = (crop_matrix(square, 128, a) @ np.c_[project_points(POINTS, R, t, K), np.ones(4)].T).T
        Q = _roll(square[:2], a)  # the pose the turned crop shows: what unturn maps back
        rolled = (crop_matrix(square, 128) @ np.c_[project_points(POINTS, Q @ R, Q @ t, K), np.ones(4)].T).T
        assert np.abs(seen - rolled).max() < tol, k
        rolled_poses.append((Q @ R, Q @ t))
    Rb, tb = unturn(np.array([p[0] for p in rolled_poses]), np.array([p[1] for p in rolled_poses]), K,
                    shifted_squares(square[None], 4), 4)
    np.testing.assert_allclose(Rb, np.repeat(R[None], 4, axis=0), atol=1e-12)
    np.testing.assert_allclose(tb, np.repeat(t[None], 4, axis=0), atol=1e-12)


def _roll(uv, angle: float) -> np.ndarray:
    """The camera roll about the ray through pixel uv, written out (Rodrigues, by hand)."""
    d = np.linalg.solve(K, np.r_[uv, 1.0])
    d /= np.linalg.norm(d)
    W = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return np.eye(3) + np.sin(angle) * W + (1 - np.cos(angle)) * W @ W


def test_decode_outputs_turns_each_turned_crops_pose_back_before_the_mean(helpers):
    """Four crops whose outputs are what each turned crop shows (the pose under its roll):
    the detection's pose is the frame's, not a mean of four different rotations."""
    meta = helpers.make_metadata(obj_ids=(1,))
    R, t = helpers.rotation(0.3, 0.5, -0.4), np.array([0.12, -0.05, 0.7])
    square = np.r_[project_points(np.zeros((1, 3)), R, t, K)[0] + [4.0, -3.0], 90.0]
    squares = shifted_squares(square[None], 4)
    rows = []
    for a in crop_angles(4):
        Q = _roll(square[:2], a)
        rot = encode_rotation(Q @ R, Q @ t, meta.rotation).reshape(9)
        rows.append(np.r_[rot, encode_translation(Q @ t, K, square, meta.translation)])
    pose = decode_outputs(np.array(rows), [Detection(1, None)], squares, K, meta, crops_per_detection=4)[0]
    np.testing.assert_allclose(pose.R, R, atol=1e-9)
    np.testing.assert_allclose(pose.t, t, atol=1e-9)


def test_turned_crops_are_the_frames_pixels_turned():
    """A 90-deg turn moves the crop's pixels as a rotation of the sampling grid about the crop
    centre: a dot right of the box centre lands below the crop centre (x towards y)."""
    image = np.zeros((240, 320, 3), np.uint8)
    image[118:123, 178:183] = 255  # a dot 40 px right of (140, 120)
    square = np.array([140.5, 120.5, 128.0])  # on pixel centres, so the dot's centre is one
    plain, turned = crop(image, square, 128, 0.0), crop(image, square, 128, np.pi / 2)
    for img, want in ((plain, (104.0, 64.0)), (turned, (64.0, 104.0))):
        ys, xs = np.nonzero(img[..., 0] > 128)
        np.testing.assert_allclose((xs.mean(), ys.mean()), want, atol=0.6)


def test_the_mean_pose_is_the_chordal_mean_and_the_mean_ray_at_the_geometric_depth():
    R = np.stack([_turn_z(10), _turn_z(-10), _turn_z(30), _turn_z(-30), np.eye(3)])
    t = np.array([[0.1, 0.0, 0.5], [0.1, 0.0, 2.0], [0.0, 0.2, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    Rm, tm = combine_poses(R, t, 5)
    np.testing.assert_allclose(Rm[0], np.eye(3), atol=1e-12)
    rays = t[:, :2] / t[:, 2:]
    np.testing.assert_allclose(tm[0, 2], 1.0)  # (0.5 * 2 * 1 * 1 * 1) ** (1 / 5)
    np.testing.assert_allclose(tm[0, :2], rays.mean(axis=0) * 1.0)
    # a crop that gave no pose is left out of its group; a group of none gives none
    R2, t2 = R.copy(), t.copy()
    R2[2], t2[3, 2] = np.nan, -1.0
    Rm, tm = combine_poses(np.concatenate([R2, R2]), np.concatenate([t2, np.full((5, 3), np.nan)]), 5)
    np.testing.assert_allclose(Rm[0], project(R[[0, 1, 4]].sum(axis=0)), atol=1e-12)
    np.testing.assert_allclose(tm[0, 2], np.exp(np.log(t[[0, 1, 4], 2]).mean()))
    assert np.isnan(tm[1]).all() and np.isnan(Rm[1]).all()


def test_the_chordal_mean_of_turns_either_side_is_the_middle_and_a_rotation():
    Rm, _ = combine_poses(np.stack([_turn_z(10.0), _turn_z(30.0)]), np.array([[0, 0, 1.0]] * 2), 2)
    np.testing.assert_allclose(Rm[0], _turn_z(20.0), atol=1e-12)
    # the half turns about x, y and z sum to -I, whose nearest orthogonal matrix is the
    # reflection -I; the mean must come out a proper rotation (det +1) all the same
    half_turns = np.stack([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])])
    Rm, _ = combine_poses(half_turns, np.array([[0, 0, 1.0]] * 3), 3)
    np.testing.assert_allclose(Rm[0] @ Rm[0].T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(Rm[0]), 1.0)


def project(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def test_decode_outputs_averages_each_detections_crops(helpers):
    meta = helpers.make_metadata(obj_ids=(1, 2))
    dets = [Detection(1, (100.0, 100.0, 60.0, 40.0)), Detection(2, (300.0, 200.0, 80.0, 80.0))]
    squares = shifted_squares(np.array([[130.0, 120.0, 72.0], [340.0, 240.0, 96.0]]), 5)
    # each crop reads the object a little differently
    codes = np.array([0.05, -0.02, 1.1]) + np.random.default_rng(0).normal(0, 0.02, (10, 3))
    outputs = np.concatenate([np.tile(np.eye(3).reshape(9), (10, 1)), codes], axis=1)
    poses = decode_outputs(outputs, dets, squares, K, meta, crops_per_detection=5)
    assert len(poses) == 2
    for b, pose in enumerate(poses):
        rows = slice(b * 5, (b + 1) * 5)
        ts = decode_translation(codes[rows], np.broadcast_to(K, (5, 3, 3)), squares[rows], meta.translation)
        z = np.exp(np.log(ts[:, 2]).mean())
        np.testing.assert_allclose(pose.t[2], z)
        np.testing.assert_allclose(pose.t[:2], (ts[:, :2] / ts[:, 2:]).mean(axis=0) * z)
        np.testing.assert_allclose(pose.crop, squares[b * 5])  # the nominal square
        assert not np.allclose(pose.t, ts[0])  # not just the nominal crop's pose
    # one crop without a pose: the others still give one; none: the nominal crop's reason
    bad = outputs.copy()
    bad[1] = np.nan
    bad[5:] = np.nan
    one, none = decode_outputs(bad, dets, squares, K, meta, crops_per_detection=5)
    assert one.valid and not none.valid and "NaN" in none.reason
    with pytest.raises(ValueError, match=r"2 detections x 5 crops need \(10, 12\) outputs"):
        decode_outputs(outputs[:2], dets, squares[:2], K, meta, crops_per_detection=5)


def test_the_pipeline_feeds_five_crops_per_box_and_returns_one_pose_each(model_factory, helpers):
    meta = helpers.make_metadata(obj_ids=(1, 2))
    table = np.array([np.concatenate([helpers.rotation(0.1, 0.2, 0.3).reshape(9), np.zeros(3)]),
                      np.concatenate([np.eye(3).reshape(9), np.zeros(3)])])
    # translation codes: the crop's channel means, so each shifted crop decodes to its own pose
    session = PoseSession(model_factory(table, meta, kind="probe"))
    frame = Frame(image=np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8),
                  index=0, timestamp=0.0, K=K)
    boxes = [(1, (100, 100, 60, 40)), (2, (300, 200, 80, 80))]
    one = PosePipeline(session).process(frame, boxes)
    five_pipeline = PosePipeline(session, test_time_crops=5)
    fed = []
    infer = session.infer
    session.infer = lambda batch, index, geometry=None: (fed.append((batch.shape, index.tolist())),
                                                         infer(batch, index, geometry))[1]
    five = five_pipeline.process(frame, boxes)
    assert fed == [((10, 3, 32, 32), [0] * 5 + [1] * 5)]
    assert len(five) == 2 and all(p.valid for p in five)
    batch, squares = five_pipeline.preprocessor.crop_boxes(frame.image, [b for _, b in boxes], 5)
    expected = decode_outputs(infer(batch, np.repeat([0, 1], 5)), [Detection(*b) for b in boxes], squares, K, meta,
                              frame_size=(640, 480), crops=batch, crops_per_detection=5)
    for a, b, e in zip(one, five, expected):
        np.testing.assert_allclose(b.R, a.R, atol=1e-9)  # the same rotation from every crop
        assert b.crop == a.crop
        assert not np.allclose(b.t, a.t)  # shifted crops decode to other translations, averaged
        np.testing.assert_allclose(b.t, e.t)
    with pytest.raises(PoselectrError, match="must be one of 1, 4, 5, got 2"):
        PosePipeline(session, test_time_crops=2)


def test_the_pipeline_feeds_four_turned_crops_per_box(model_factory, helpers):
    meta = helpers.make_metadata(obj_ids=(1, 2), camera_roll=(-180.0, 180.0))
    table = np.array([np.concatenate([helpers.rotation(0.1, 0.2, 0.3).reshape(9), np.zeros(3)])] * 2)
    session = PoseSession(model_factory(table, meta, kind="probe"))
    image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    frame = Frame(image=image, index=0, timestamp=0.0, K=K)
    pipe = PosePipeline(session, test_time_crops=4)
    fed = []
    infer = session.infer
    session.infer = lambda batch, index, geometry=None: (fed.append(batch.copy()), infer(batch, index, geometry))[1]
    poses = pipe.process(frame, [(1, (100, 100, 60, 40)), (2, (300, 200, 80, 80))])
    assert len(poses) == 2 and all(p.valid for p in poses) and pipe.stats.crops == 8
    batch = fed[0]
    assert batch.shape == (8, 3, 32, 32)
    square = np.array(poses[0].crop)
    for k, a in enumerate(crop_angles(4)):  # the nominal square turned, not shifted
        want = pipe.preprocessor.normalize(crop(image, square, 32, a)[None])[0]
        np.testing.assert_allclose(batch[k], want, atol=1e-6)


def test_turned_crops_are_refused_for_models_not_trained_on_every_roll(model_factory, helpers):
    """A model trained on upright views (LM-O's: rolls of +-30 deg) or one that does not say
    gets a one-line refusal naming the fix, not poses from views it never saw (the LM-O model:
    48.8 -> 14.2% on validation with turned crops); shifted crops stay open to every model."""
    table = np.array([np.concatenate([np.eye(3).reshape(9), [0.0, 0.0, 1.0]])])
    for roll, seen in [(None, "does not record the camera rolls"), ((-30.0, 30.0), "rolls of -30 .. 30 deg only")]:
        session = PoseSession(model_factory(table, helpers.make_metadata(camera_roll=roll)))
        with pytest.raises(PoselectrError, match=seen) as e:
            PosePipeline(session, test_time_crops=4)
        assert "\n" not in str(e.value) and "--test-time-crops 5" in str(e.value)
        assert PosePipeline(session, test_time_crops=5).test_time_crops == 5
    assert check_turns(4, (-180.0, 180.0)) == 4 and check_turns(4, (-179.5, 180.0)) == 4
    assert check_turns(1, None) == 1


def test_whole_frame_crops_of_several_detections_are_each_detections_five(model_factory, helpers):
    meta = helpers.make_metadata(obj_ids=(1, 2))
    table = np.array([np.concatenate([np.eye(3).reshape(9), [0.0, 0.0, 1.0]])] * 2)
    session = PoseSession(model_factory(table, meta))
    fed = []
    infer = session.infer
    session.infer = lambda batch, index, geometry=None: (fed.append((batch.copy(), index.copy())),
                                                         infer(batch, index, geometry))[1]
    frame = Frame(image=np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8),
                  index=0, timestamp=0.0, K=K)
    poses = PosePipeline(session, test_time_crops=5).process(frame, [(1, None), (2, None)])
    batch, index = fed[0]
    assert len(poses) == 2 and batch.shape[0] == 10 and index.tolist() == [0] * 5 + [1] * 5
    np.testing.assert_array_equal(batch[:5], batch[5:])  # the frame's five crops, for each object
    assert not np.allclose(batch[0], batch[1])  # a group holds five different crops


def _box_refined_meta(helpers):
    """A metadata whose object is a 100 x 60 x 40 mm box refined wholly by its box fit."""
    from dataclasses import replace

    corners = [(x, y, z) for x in (-0.05, 0.05) for y in (-0.03, 0.03) for z in (-0.02, 0.02)]
    meta = helpers.make_metadata(obj_ids=(1,), translation="absolute")
    obj = replace(meta.objects[0], outline=tuple(corners), box_fit=(1.0, 0.0))
    return replace(meta, objects=(obj,)), np.array(corners)


def test_the_box_refinement_runs_once_on_the_averaged_pose_and_not_on_tracked_boxes(helpers):
    from runtime.box_fit import projected_extent, refine_batch

    meta, corners = _box_refined_meta(helpers)
    R_true, t_true = helpers.rotation(0.5, -0.3, 0.2), np.array([0.02, -0.01, 0.6])
    u0, u1, v0, v1 = projected_extent(R_true, t_true, corners, K)
    box = (u0 + 0.5, v0 + 0.5, u1 - u0, v1 - v0)
    # each crop's rotation a different few degrees off, its translation 3-5% too far
    Rs = [helpers.rotation(0.5 + 0.05 * k, -0.3 - 0.03 * k, 0.2 + 0.04 * (k % 2)) for k in range(5)]
    ts = [t_true * (1.03 + 0.005 * k) for k in range(5)]
    outputs = np.array([np.concatenate([R.reshape(9), t]) for R, t in zip(Rs, ts)])
    squares = shifted_squares(np.array([[u0 + (u1 - u0) / 2, v0 + (v1 - v0) / 2, 1.2 * max(u1 - u0, v1 - v0)]]), 5)
    given, tracked = (decode_outputs(outputs, [Detection(1, box, tracked=tr)], squares, K, meta, (640, 480),
                                     crops_per_detection=5)[0] for tr in (False, True))
    R_mean, t_mean = combine_poses(np.array(Rs), np.array(ts), 5)
    expected, _ = refine_batch(R_mean, t_mean, [1], K, np.array([box]), meta.objects, (640, 480))
    np.testing.assert_allclose(given.R, R_mean[0], atol=1e-12)
    np.testing.assert_allclose(given.t, expected[0], atol=1e-9)  # fitted once, at the mean rotation
    per_crop, _ = refine_batch(np.array(Rs), np.array(ts), [1] * 5, K, np.array([box] * 5), meta.objects, (640, 480))
    assert not np.allclose(given.t, combine_poses(np.array(Rs), per_crop, 5)[1][0], atol=1e-6)
    np.testing.assert_allclose(tracked.t, t_mean[0], atol=1e-12)  # no refinement by the tracker's box
