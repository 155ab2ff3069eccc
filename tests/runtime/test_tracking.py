"""Tracking by pose: boxes follow poses, tracks are dropped for the right reasons and restart."""

from __future__ import annotations

import numpy as np
import pytest

from poselectr.symmetry import axis_angle_matrix
from runtime.errors import PoselectrError
from runtime.metadata import ObjectInfo
from runtime.postprocess import Pose
from runtime.tracking import (
    COASTING,
    LOST,
    STARTED,
    TRACKING,
    PoseTracker,
    TrackerConfig,
    projected_box,
)

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
W, H = 640, 480
CUBE = ObjectInfo(1, "cube", 0.17, False, (-0.05, -0.05, -0.05), (0.1, 0.1, 0.1))
BAR = ObjectInfo(2, "bar", 0.25, False, (-0.1, -0.02, -0.02), (0.2, 0.04, 0.04))


def _pose(obj: ObjectInfo, t, R=np.eye(3), valid=True) -> Pose:
    return Pose(obj.obj_id, obj.name, np.asarray(R, float), np.asarray(t, float), None, (0, 0, 0),
                valid=valid, reason="" if valid else "behind the camera")


def _centre_side(box):
    x, y, w, h = box
    return np.array([x + w / 2, y + h / 2, max(w, h)])


def _detection(obj, t, shrink=0.8):
    """A detector's box: tighter than the projected 3D box, on the same centre."""
    x, y, w, h = projected_box(obj, np.eye(3), np.asarray(t, float), K)
    return obj.obj_id, (x + (1 - shrink) * w / 2, y + (1 - shrink) * h / 2, shrink * w, shrink * h)


def _motion(k):
    return np.array([-0.15 + 0.012 * k, 0.02 - 0.004 * k, 0.7])


def test_boxes_follow_constant_motion_at_the_detectors_scale():
    tracker = PoseTracker([CUBE], TrackerConfig(size="pose"))
    det = _detection(CUBE, _motion(0))
    for k in range(8):  # (beyond, the right edge's extreme corner switches: a kink in the motion)
        (box,) = tracker.boxes([det])  # given every frame, like --box: only the first one starts it
        if k == 0:
            assert box.box == det[1]
        elif k >= 2:  # constant velocity needs two poses; from then the prediction is exact
            want = _centre_side(projected_box(CUBE, np.eye(3), _motion(k), K))
            want[2] *= 0.8
            got = _centre_side(box.box)
            np.testing.assert_allclose(got[:2], want[:2], atol=1e-6)
            # the side is extrapolated in log scale; perspective makes the true one not quite so
            np.testing.assert_allclose(got[2], want[2], rtol=1e-3)
        tracker.update([_pose(CUBE, _motion(k))], K, W, H)
        assert tracker.tracks[1].state == TRACKING and tracker.tracks[1].restarts == 0
    assert tracker.tracks[1].poses == 8


def test_without_velocity_the_box_is_last_frames():
    tracker = PoseTracker([CUBE], TrackerConfig(velocity=False, size="pose"))
    tracker.boxes([_detection(CUBE, _motion(0))])
    for k in range(3):
        tracker.update([_pose(CUBE, _motion(k))], K, W, H)
    (box,) = tracker.boxes()
    want = _centre_side(projected_box(CUBE, np.eye(3), _motion(2), K))
    np.testing.assert_allclose(_centre_side(box.box)[:2], want[:2], atol=1e-6)


def test_a_rotating_object_gets_the_box_of_its_pose():
    """The box comes from the pose, rotation included: a bar turning end-on shrinks its box."""
    tracker = PoseTracker([BAR], TrackerConfig(velocity=False, size="pose"))
    t = np.array([0.0, 0.0, 0.6])
    tracker.boxes([_detection(BAR, t, shrink=1.0)])
    tracker.update([_pose(BAR, t)], K, W, H)
    wide = tracker.tracks[2].box[2]
    turn = np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]])  # the long x axis onto the optical axis
    tracker.update([_pose(BAR, t, R=turn)], K, W, H)
    assert tracker.tracks[2].box[2] < 0.4 * wide


def test_depth_sizing_ignores_the_rotation_and_scales_with_depth():
    """The default: a wrong rotation moves neither the box's centre nor its side; twice as far
    away, half the side."""
    tracker = PoseTracker([BAR], TrackerConfig(velocity=False))
    t = np.array([0.05, 0.0, 0.6])
    tracker.boxes([_detection(BAR, t, shrink=1.0)])
    tracker.update([_pose(BAR, t)], K, W, H)
    first = _centre_side(tracker.tracks[2].box)
    turn = np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]])
    tracker.update([_pose(BAR, t, R=turn)], K, W, H)
    np.testing.assert_allclose(_centre_side(tracker.tracks[2].box), first, atol=1e-6)
    tracker.update([_pose(BAR, t * [1, 1, 1.1])], K, W, H)  # within a diameter per frame
    assert _centre_side(tracker.tracks[2].box)[2] == pytest.approx(first[2] / 1.1)
    x, y, w, h = _detection(BAR, t, shrink=1.0)[1]
    assert first[2] == pytest.approx(max(w, h))  # at the starting box's scale


def test_a_track_leaving_the_frame_is_dropped_and_restarts_from_the_next_box():
    tracker = PoseTracker([CUBE])
    det = _detection(CUBE, _motion(0))
    tracker.boxes([det])
    lost = []
    for k in range(60):
        t = np.array([0.05 * k, 0.0, 0.7])  # 5 cm a frame to the right: out at x ~ 0.37 m
        lost = tracker.update([_pose(CUBE, t)], K, W, H)
        if lost:
            break
    assert lost and lost[0].obj_id == 1 and 0.3 < 0.05 * k < 0.5
    assert tracker.tracks[1].state == LOST and "left the frame" in tracker.tracks[1].reason
    assert tracker.boxes() == []  # nothing to crop until a box is given
    (box,) = tracker.boxes([det])
    assert box.box == det[1] and tracker.tracks[1].state == STARTED and tracker.tracks[1].restarts == 1


@pytest.mark.parametrize("bad", ["jump", "invalid"])
def test_bad_poses_coast_on_the_last_box_then_drop(bad):
    tracker = PoseTracker([CUBE], TrackerConfig(patience=2, size="pose"))
    tracker.boxes([_detection(CUBE, _motion(0))])
    tracker.update([_pose(CUBE, _motion(0))], K, W, H)
    tracker.update([_pose(CUBE, _motion(1))], K, W, H)
    good_box = tracker.tracks[1].box

    def bad_pose():
        if bad == "jump":  # 0.2 m > 1 diameter (0.17 m) in one frame
            return _pose(CUBE, _motion(1) + [0.2, 0.0, 0.0])
        return _pose(CUBE, [np.nan] * 3, valid=False)

    for _ in range(2):
        assert tracker.update([bad_pose()], K, W, H) == []
        assert tracker.tracks[1].state == COASTING
    # coasting holds the last good measurement (no velocity: that motion led astray)
    np.testing.assert_allclose(_centre_side(tracker.tracks[1].box)[:2],
                               _centre_side(projected_box(CUBE, np.eye(3), _motion(1), K))[:2], atol=1e-6)
    assert tracker.tracks[1].box != good_box
    # a good pose in between resets the count
    tracker.update([_pose(CUBE, _motion(2))], K, W, H)
    assert tracker.tracks[1].state == TRACKING and tracker.tracks[1].misses == 0
    for _ in range(2):
        tracker.update([bad_pose()], K, W, H)
    (lost,) = tracker.update([bad_pose()], K, W, H)
    assert lost.state == LOST and ("jumped" in lost.reason if bad == "jump" else "invalid" in lost.reason)


def test_fresh_detections_re_anchor_a_live_track_and_several_objects_track_at_once():
    tracker = PoseTracker([CUBE, BAR])
    t2 = np.array([0.1, 0.05, 0.9])
    tracker.boxes([_detection(CUBE, _motion(0)), _detection(BAR, t2)])
    tracker.update([_pose(CUBE, _motion(0)), _pose(BAR, t2)], K, W, H)
    assert [tr.state for tr in tracker.tracks.values()] == [TRACKING, TRACKING]
    fresh = (2, (10.0, 20.0, 30.0, 40.0))
    boxes = tracker.boxes([fresh], override=True)
    assert [(b.obj_id, b.box) for b in boxes][0] == fresh and boxes[1].obj_id == 1  # fresh first
    assert tracker.tracks[2].state == STARTED and tracker.tracks[2].restarts == 0
    again = {b.obj_id: b.box for b in tracker.boxes([(2, (0.0, 0.0, 5.0, 5.0))])}
    assert again[2] == fresh[1]  # not a fresh one (no override): the live track keeps its box


def test_bad_boxes_and_settings_are_one_line_errors():
    tracker = PoseTracker([CUBE])
    with pytest.raises(PoselectrError, match="object 7, which the model does not know"):
        tracker.boxes([(7, (0, 0, 10, 10))])
    with pytest.raises(PoselectrError, match="needs a box to start from"):
        tracker.boxes([(1, None)])
    with pytest.raises(PoselectrError, match="max_jump"):
        TrackerConfig(max_jump=0)
    with pytest.raises(PoselectrError, match="patience"):
        TrackerConfig(patience=-1)
    with pytest.raises(PoselectrError, match="size is one of depth, pose"):
        TrackerConfig(size="sphere")


def _two_tracks(t_cube, t_bar, config=None):
    tracker = PoseTracker([CUBE, BAR], config)
    tracker.boxes([_detection(CUBE, t_cube), _detection(BAR, t_bar)])
    tracker.update([_pose(CUBE, t_cube), _pose(BAR, t_bar)], K, W, H)
    return tracker


def test_a_track_that_slides_onto_another_object_is_dropped_as_an_identity_swap():
    cube = np.array([0.0, 0.0, 0.8])
    bar = cube + [0.3, 0.0, 0.0]
    tracker = _two_tracks(cube, bar)
    # the bar's box slides onto the cube, 12 cm a frame (under max_jump): its poses follow it
    lost = []
    for k in range(1, 4):
        lost = tracker.update([_pose(CUBE, cube), _pose(BAR, bar - [0.12 * k, 0.0, 0.0])], K, W, H)
        if lost:
            break
    # at 18 cm the two still fit; at 6 cm they do not: the cube's half-width (5 cm) + the bar's
    # (2 cm) is the least
    assert k == 2 and [tr.obj_id for tr in lost] == [2]
    assert "overlaps cube's" in tracker.tracks[2].reason and "identity swap" in tracker.tracks[2].reason
    assert tracker.tracks[1].state == TRACKING
    (box,) = tracker.boxes()  # only the cube is cropped now; the bar waits for a box
    assert box.obj_id == 1


@pytest.mark.parametrize("offset", [[0.075, 0.0, 0.0], [0.0, 0.0, 0.3]], ids=["touching", "behind"])
def test_objects_side_by_side_or_one_behind_the_other_keep_their_tracks(offset):
    cube = np.array([0.0, 0.0, 0.8])
    tracker = _two_tracks(cube, cube + offset)  # "behind": same image position, 30 cm deeper
    tracker.update([_pose(CUBE, cube), _pose(BAR, cube + offset)], K, W, H)
    assert [tr.state for tr in tracker.tracks.values()] == [TRACKING, TRACKING]


def test_a_fresh_detection_is_trusted_over_an_old_track_it_overlaps():
    cube = np.array([0.0, 0.0, 0.8])
    tracker = _two_tracks(cube, cube + [0.3, 0.0, 0.0])
    tracker.update([_pose(CUBE, cube), _pose(BAR, cube + [0.3, 0.0, 0.0])], K, W, H)
    # a detector says the bar is where the cube's track is: the cube's track is the swapped one
    tracker.boxes([_detection(BAR, cube)], override=True)
    lost = tracker.update([_pose(CUBE, cube), _pose(BAR, cube)], K, W, H)  # the cube did not move
    assert [tr.obj_id for tr in lost] == [1] and tracker.tracks[2].state == TRACKING


def test_the_overlap_check_can_be_switched_off():
    cube = np.array([0.0, 0.0, 0.8])
    tracker = _two_tracks(cube, cube + [0.01, 0.0, 0.0], TrackerConfig(min_separation=0))
    assert [tr.state for tr in tracker.tracks.values()] == [TRACKING, TRACKING]
    with pytest.raises(PoselectrError, match="min_separation"):
        TrackerConfig(min_separation=-1)


def _frame(t, colour_bgr, rng_seed=0):
    """A textured grey frame with a filled square of `colour_bgr` where CUBE at `t` projects."""
    rng = np.random.default_rng(rng_seed)
    img = rng.integers(90, 150, size=(H, W, 3), dtype=np.uint8)
    cx, cy, side = _centre_side(projected_box(CUBE, np.eye(3), np.asarray(t, float), K))
    half = int(0.35 * side)
    img[int(cy) - half:int(cy) + half, int(cx) - half:int(cx) + half] = colour_bgr
    return img


@pytest.mark.parametrize("swap", [(40, 200, 40), (60, 60, 60)], ids=["red-to-green", "silver-to-dark"])
def test_a_track_whose_box_starts_showing_another_object_is_dropped(swap):
    # one tracked object: no second track to overlap with, only the pixels show the swap
    start = (40, 40, 200) if swap[0] == 40 else (190, 190, 190)
    for check in (0.4, 0.0):
        tracker = PoseTracker([CUBE], TrackerConfig(max_appearance=check, patience=1))
        tracker.boxes([_detection(CUBE, _motion(0))])
        lost = []
        for k in range(12):
            colour = start if k < 6 else swap  # from frame 6 the crop shows another object
            lost = tracker.update([_pose(CUBE, _motion(k))], K, W, H, image=_frame(_motion(k), colour))
            if lost:
                break
        if check:
            assert lost and k == 7 and "no longer looks like the object" in lost[0].reason
        else:
            assert not lost and tracker.tracks[1].state == TRACKING


def test_slow_light_changes_and_moving_texture_keep_the_track():
    tracker = PoseTracker([CUBE], TrackerConfig(max_appearance=0.4, patience=0))
    tracker.boxes([_detection(CUBE, _motion(0))])
    for k in range(20):  # the object's red dims to 45% over 20 frames; the background changes
        red = (np.array([40, 40, 200]) * (1 - 0.03 * k)).astype(np.uint8)
        assert tracker.update([_pose(CUBE, _motion(k))], K, W, H,
                              image=_frame(_motion(k), tuple(int(c) for c in red), rng_seed=k)) == []
    assert tracker.tracks[1].state == TRACKING


def test_colour_signature_and_distance():
    from runtime.appearance import colour_signature, signature_distance

    img = _frame(_motion(0), (40, 40, 200))
    cx, cy, side = _centre_side(projected_box(CUBE, np.eye(3), _motion(0), K))
    a = colour_signature(img, (cx, cy), side)
    assert a.sum() == pytest.approx(1.0) and signature_distance(a, a) == pytest.approx(0.0, abs=1e-7)
    assert colour_signature(img, (-500.0, -500.0), 50.0) is None
    b = colour_signature(_frame(_motion(0), (40, 200, 40)), (cx, cy), side)
    assert signature_distance(a, b) > 0.9  # no bin in common
    with pytest.raises(PoselectrError, match="Hellinger"):
        TrackerConfig(max_appearance=1.5)


def _cone_with_outline():
    """A cone (base radius 40 mm at z = -40 mm, apex at z = +40 mm) and its outline points."""
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    base = np.c_[0.04 * np.cos(a), 0.04 * np.sin(a), np.full(24, -0.04)]
    outline = np.vstack([base, [[0.0, 0.0, 0.04]]])
    info = ObjectInfo(4, "cone", 0.0894, True, (-0.04, -0.04, -0.04), (0.08, 0.08, 0.08),
                      outline=tuple(map(tuple, outline)))
    return info, outline


def test_depth_sizing_centres_the_box_on_the_outline_where_a_detector_would():
    """Seen from 45 deg above, a cone's box centre projects 17% of its box off its silhouette's
    centre: crops centred there sit outside the network's training shifts (the demo's cone lost
    20 points of tracked accuracy to it)."""
    from dataclasses import replace

    cone, outline = _cone_with_outline()
    R, t = axis_angle_matrix([1.0, 0.0, 0.0], -np.pi / 4), np.array([0.02, 0.01, 0.6])
    uv = np.c_[(outline @ R.T + t)[:, :2] / (outline @ R.T + t)[:, 2:]] * 600.0 + [320.0, 240.0]
    silhouette = 0.5 * (uv.min(0) + uv.max(0))
    centres = {}
    for name, obj in (("outline", cone), ("box", replace(cone, outline=()))):
        tracker = PoseTracker([obj], TrackerConfig(velocity=False))
        tracker.boxes([(4, tuple(projected_box(obj, R, t, K)))])
        tracker.update([_pose(obj, t, R=R)], K, W, H)
        centres[name] = _centre_side(tracker.tracks[4].box)
    np.testing.assert_allclose(centres["outline"][:2], silhouette, atol=1e-6)
    off = np.abs(centres["box"][:2] - silhouette).max() / centres["box"][2]
    assert off > 0.1  # without the outline the box sits off the silhouette


def test_pose_sizing_uses_the_outline_so_a_spin_about_a_round_axis_keeps_the_box():
    """With corners, a cone spun about its own axis changes its box by pixels; its outline
    (24 base points + apex) looks the same after a turn by one of its 24 steps."""
    from dataclasses import replace

    cone, _ = _cone_with_outline()
    tilt, t = axis_angle_matrix([1.0, 0.3, 0.0], 0.8), np.array([0.05, -0.02, 0.55])
    spun = tilt @ axis_angle_matrix([0.0, 0.0, 1.0], 3 * 2 * np.pi / 24)
    ratio = {}
    for name, obj in (("outline", cone), ("corners", replace(cone, outline=()))):
        tracker = PoseTracker([obj], TrackerConfig(velocity=False, size="pose"))
        tracker.boxes([(4, tuple(projected_box(obj, tilt, t, K)))])
        tracker.update([_pose(obj, t, R=tilt)], K, W, H)
        first = tracker.tracks[4].box[2]
        tracker.update([_pose(obj, t, R=spun)], K, W, H)
        ratio[name] = tracker.tracks[4].box[2] / first
    assert ratio["outline"] == pytest.approx(1.0, abs=1e-6)
    assert abs(ratio["corners"] - 1.0) > 0.03
