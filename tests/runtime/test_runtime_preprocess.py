"""Preprocessing: frame checks and conversions, boxes, crops, normalization, undistortion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from runtime.geometry import crop_matrix
from runtime.intrinsics import CameraIntrinsics
from runtime.preprocess import (
    FrameError,
    Normalizer,
    Preprocessor,
    Undistorter,
    check_box,
    crop,
    to_bgr_uint8,
)

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])


def test_bgr_uint8_passes_through():
    img = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)
    assert to_bgr_uint8(img) is img


def test_grey_and_bgra_are_converted():
    grey = np.arange(20, dtype=np.uint8).reshape(4, 5)
    for g in (grey, grey[..., None]):
        out = to_bgr_uint8(g)
        assert out.shape == (4, 5, 3)
        assert all(np.array_equal(out[..., c], grey) for c in range(3))
    bgra = np.dstack([np.full((4, 5), v, np.uint8) for v in (10, 20, 30, 40)])
    out = to_bgr_uint8(bgra)
    assert out.shape == (4, 5, 3) and out[0, 0].tolist() == [10, 20, 30]


def test_uint16_and_float_scaling():
    u16 = np.array([[0, 257, 65535]], np.uint16)[..., None].repeat(3, axis=2)
    assert to_bgr_uint8(u16)[0, :, 0].tolist() == [0, 1, 255]
    f = np.array([[0.0, 0.5, 1.0]], np.float32)[..., None].repeat(3, axis=2)
    assert to_bgr_uint8(f)[0, :, 0].tolist() == [0, 128, 255]


@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((0, 5, 3), np.uint8), "empty"),
        (np.zeros((4, 5, 2), np.uint8), "2 channels"),
        (np.zeros((4, 5, 3, 1), np.uint8), "shape"),
        (np.zeros(7, np.uint8), "shape"),
        (np.zeros((4, 5, 3), np.int32), "dtype int32"),
        (np.full((4, 5, 3), 2.0, np.float32), r"\[0, 1\]"),
        (np.full((4, 5, 3), -0.1), r"\[0, 1\]"),
        (np.array([[[0.5, np.nan, 0.5]]], np.float32), "NaN"),
        (np.array([[[0.5, np.inf, 0.5]]]), "NaN or inf"),
        ([[1, 2, 3]], "numpy array"),
    ],
)
def test_bad_frames_are_refused(image, message):
    with pytest.raises(FrameError, match=message):
        to_bgr_uint8(image)


def test_boxes_checked():
    assert check_box((-10, -10, 20, 20), 64, 48) == (-10.0, -10.0, 20.0, 20.0)  # partly outside: ok
    assert check_box((0, 0, 10, 6400), 64, 48) == (0.0, 0.0, 10.0, 6400.0)  # 100 frames: the limit
    for box, message in [
        ((0, 0, 0, 10), "zero or negative area"),
        ((0, 0, 10, -1), "zero or negative area"),
        ((64, 0, 10, 10), "outside the 64x48 frame"),
        ((-20, 0, 20, 10), "outside"),
        ((0, 48, 5, 5), "outside"),
        ((0, np.nan, 5, 5), "NaN"),
        ((0, 0, 5), "4 numbers"),
        ((0, 0, 1, 1.7e308), "over 100x the 64x48 frame"),  # x 1.2 crop scale would be inf
    ]:
        with pytest.raises(FrameError, match=message):
            check_box(box, 64, 48)


def test_crop_takes_the_box_region():
    img = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    # side 16 at scale 1: crop_matrix is a pure shift, so the crop is the pixels themselves
    out = crop(img, np.array([30.0, 20.0, 16.0]), 16)
    np.testing.assert_array_equal(out, img[12:28, 22:38])
    # beyond the frame edge: black padding
    out = crop(img, np.array([0.0, 0.0, 16.0]), 16)
    assert not out[:8].any() and not out[:, :8].any()
    np.testing.assert_array_equal(out[8:, 8:], img[:8, :8])


def test_normalizer_matches_float64_reference(helpers):
    rng = np.random.default_rng(2)
    crops = rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    for colour in ("RGB", "BGR"):
        meta = helpers.make_metadata(8, colour=colour, mean=(0.1, 0.2, 0.3), std=(0.5, 0.25, 0.125))
        x = Normalizer(meta)(crops)
        assert x.dtype == np.float32 and x.shape == (2, 3, 8, 8) and x.flags.c_contiguous
        ordered = crops[..., ::-1] if colour == "RGB" else crops
        ref = (ordered / 255.0 - np.array(meta.mean)) / np.array(meta.std)
        np.testing.assert_allclose(x, ref.transpose(0, 3, 1, 2), rtol=1e-5, atol=1e-5)


def test_preprocessor_batches_boxes_and_whole_frame(helpers):
    meta = helpers.make_metadata(16, crop_scale=1.5)
    pre = Preprocessor(meta)
    img = np.zeros((48, 64, 3), np.uint8)
    batch, squares, frame = pre(img, [(10, 10, 8, 4), (20, 30, 6, 12)])
    assert batch.shape == (2, 3, 16, 16) and batch.dtype == np.float32
    np.testing.assert_allclose(squares, [[14, 12, 12], [23, 36, 18]])
    batch, squares, _ = pre(img, None)
    # whole frame: the square around it, no crop_scale margin
    np.testing.assert_allclose(squares, [[32, 24, 64]])
    with pytest.raises(FrameError, match="outside"):
        pre(img, [(100, 100, 5, 5)])


def test_undistortion_moves_points_to_the_pinhole_projection():
    dist = np.array([-0.3, 0.1, 0.001, -0.002, 0.0])
    cam = CameraIntrinsics(K=K, dist=dist, width=640, height=480)
    X = np.array([[0.25, -0.18, 0.5]])  # a point well off-centre, where distortion is large
    distorted, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)
    u, v = distorted.reshape(2)
    img = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(img, (int(round(u)), int(round(v))), 3, (255, 255, 255), -1)
    und = Undistorter(cam)
    out = und(img)
    ys, xs = np.nonzero(out[..., 0] > 128)
    ideal = (K @ X[0])[:2] / X[0, 2]
    assert np.hypot(u - ideal[0], v - ideal[1]) > 10  # the test would see a wrong map
    # the dot sits where the pinhole model with the same K puts it (dot rounding: 0.5 px)
    assert np.hypot(xs.mean() - ideal[0], ys.mean() - ideal[1]) < 1.0
    und(img)
    assert list(und._maps) == [(640, 480)]  # maps computed once for the frame size


def test_crops_are_undistorted_alone_as_the_whole_frame_would_be(helpers):
    """The runtime undistorts only its crops: each equals the crop of the undistorted frame up
    to one interpolation (the whole-frame path resamples twice), black beyond the frame's edge
    as there, and a dot of the distorted frame lands where the pinhole model puts it."""
    dist = np.array([-0.3, 0.1, 0.001, -0.002, 0.0])
    cam = CameraIntrinsics(K=K, dist=dist, width=640, height=480)
    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 4.0)
    frame = np.maximum(frame, 1)  # black means "outside" only
    und = Undistorter(cam)
    whole = und(frame)
    for sq in (np.array([420.0, 140.0, 150.0]), np.array([610.0, 30.0, 120.0]),
               np.array([800.0, -100.0, 200.0])):
        a = und.crop(frame, sq, 64).astype(int)
        b = crop(whole, sq, 64).astype(int)
        both = (a > 0) & (b > 0)
        if both.any():
            assert np.abs(a - b)[both].mean() < 0.5 and np.abs(a - b)[both].max() <= 3
        assert ((a == 0) == (b == 0)).mean() > 0.97  # black where the frame ends, in both
    assert (a == 0).mean() > 0.9  # far outside the frame: black, not the lens polynomial folded
    X = np.array([[0.25, -0.18, 0.5]])
    distorted, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)
    dot = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(dot, tuple(int(round(v)) for v in distorted.reshape(2)), 3, (255, 255, 255), -1)
    ideal = (K @ X[0])[:2] / X[0, 2]
    sq = np.array([ideal[0] + 7.0, ideal[1] - 5.0, 64.0])  # the dot off the crop's centre
    out = und.crop(dot, sq, 128)
    ys, xs = np.nonzero(out[..., 0] > 128)
    want = crop_matrix(sq, 128) @ np.array([ideal[0], ideal[1], 1.0])
    assert np.hypot(xs.mean() - want[0], ys.mean() - want[1]) < 2.0  # 1 px of the frame
    assert list(und._maps) == [(640, 480)]  # crops build no whole-frame tables of their own


def test_turned_crops_are_undistorted_alone_as_the_whole_frame_would_be():
    """A turned test-time crop (`--test-time-crops 4`) from the distorted frame equals the
    turned crop of the undistorted frame, black where it reaches past the frame (the black is
    masked through the turn, not as an axis-aligned band)."""
    cam = CameraIntrinsics(K=K, dist=np.array([-0.3, 0.1, 0.001, -0.002, 0.0]), width=640, height=480)
    rng = np.random.default_rng(0)
    frame = np.maximum(cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (0, 0), 4.0), 1)
    und = Undistorter(cam)
    whole = und(frame)
    for sq in (np.array([420.0, 140.0, 150.0]), np.array([610.0, 30.0, 120.0])):
        for angle in (np.pi / 2, np.pi, -np.pi / 2):
            a = und.crop(frame, sq, 64, angle).astype(int)
            b = crop(whole, sq, 64, angle).astype(int)
            both = (a > 0) & (b > 0)
            assert np.abs(a - b)[both].mean() < 0.5 and np.abs(a - b)[both].max() <= 3
            assert ((a == 0) == (b == 0)).mean() > 0.97
    # the corner crop reaches past the top-right corner: which crop side is black turns with it
    plain, turned = und.crop(frame, sq, 64), und.crop(frame, sq, 64, np.pi / 2)
    assert (plain[:8] == 0).all() and not (plain[-8:] == 0).all()  # above the frame: the top rows
    assert (turned[:, -8:] == 0).all() and not (turned[:, :8] == 0).all()  # turned: the right side


def test_half_size_crops_are_undistorted_with_the_half_size_camera():
    """A camera calibrated at 640x480 filming 320x240: the crop path scales K as the
    whole-frame path does (a crop built with the full-size K lands pixels off)."""
    dist = np.array([-0.25, 0.08, 0.0, 0.0, 0.0])
    cam = CameraIntrinsics(K=K, dist=dist, width=640, height=480)
    rng = np.random.default_rng(2)
    frame = np.maximum(cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), (0, 0), 2.0), 1)
    und = Undistorter(cam)
    sq = np.array([270.0, 50.0, 60.0])  # near the corner, where the two cameras disagree most
    a = und.crop(frame, sq, 64).astype(int)
    b = crop(und(frame), sq, 64).astype(int)
    both = (a > 0) & (b > 0)
    assert both.mean() > 0.5 and np.abs(a - b)[both].mean() < 1.0


def test_preprocessor_undistorts_crops_not_frames(helpers):
    dist = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
    cam = CameraIntrinsics(K=K, dist=dist, width=640, height=480)
    frame = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    pre = Preprocessor(helpers.make_metadata(32), cam)
    prepared = pre.prepare_frame(frame)
    assert prepared is frame  # no whole-frame remap for the crops' sake
    batch, squares = pre.crop_boxes(prepared, [(400.0, 100.0, 60.0, 50.0)])
    plain, _ = Preprocessor(helpers.make_metadata(32)).crop_boxes(
        Undistorter(cam)(frame), [(400.0, 100.0, 60.0, 50.0)])
    assert np.abs(batch - plain).mean() < 0.5 * np.abs(plain).mean()  # same picture
    np.testing.assert_array_equal(pre.undistort_frame(prepared), Undistorter(cam)(frame))


def test_undistortion_uses_scaled_intrinsics_and_skips_zero_distortion():
    cam = CameraIntrinsics(K=K, dist=np.zeros(5), width=640, height=480)
    img = np.zeros((240, 320, 3), np.uint8)
    und = Undistorter(cam)
    assert und(img) is img  # nothing to undistort: no copy, no remap
    assert und.intrinsics_for(320, 240).K[0, 0] == 250.0


def test_half_size_frames_are_undistorted_with_the_half_size_camera():
    """A camera calibrated at 640x480 filming 320x240: a dot near the corner lands where the
    scaled camera (K / 2, same distortion) says, which full-size tables would miss by pixels."""
    dist = np.array([-0.25, 0.08, 0.0, 0.0, 0.0])
    cam = CameraIntrinsics(K=K, dist=dist, width=640, height=480)
    img = np.zeros((240, 320, 3), np.uint8)
    img[38:43, 278:283] = 255  # a 5x5 dot centred on (280, 40)
    out = Undistorter(cam)(img)
    ys, xs = np.nonzero(out[..., 0] > 60)
    w = out[ys, xs, 0].astype(float)
    got = np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])
    Ks = cam.scaled_to(320, 240).K
    np.testing.assert_allclose(Ks[:2, :2], K[:2, :2] / 2)
    np.testing.assert_allclose(Ks[:2, 2], K[:2, 2] / 2, atol=0.5)
    want = cv2.undistortPoints(np.array([[[280.0, 40.0]]]), Ks, dist, P=Ks)[0, 0]
    np.testing.assert_allclose(got, want, atol=1.0)
    wrong = cv2.undistortPoints(np.array([[[280.0, 40.0]]]), K, dist, P=K)[0, 0]
    assert np.linalg.norm(wrong - want) > 3  # the test can tell the two apart
