"""PosePipeline end to end on tiny ONNX models: known codes give back known poses."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import PoselectrError
from runtime.geometry import encode_translation, square_box
from runtime.intrinsics import CameraIntrinsics
from runtime.metadata import MetadataError
from runtime.pipeline import PosePipeline
from runtime.session import PoseSession
from runtime.sources import Frame

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def code_for(R, t, K, box, crop_scale, mode="site"):
    sq = square_box(*box, crop_scale)
    return np.concatenate([R.reshape(-1), encode_translation(t, K, sq, mode)])


@pytest.fixture
def scene(helpers):
    """Two objects with known poses and boxes, and the model that outputs their codes."""
    R1, t1 = helpers.rotation(0.4, -0.2, 1.3), np.array([0.06, -0.02, 0.7])
    R2, t2 = helpers.rotation(-2.0, 0.9, 0.1), np.array([-0.10, 0.05, 1.1])
    box1, box2 = (380.0, 180.0, 80.0, 70.0), (150.0, 260.0, 50.0, 64.0)
    return dict(R=(R1, R2), t=(t1, t2), box=(box1, box2))


def test_round_trip_through_the_pipeline(model_factory, helpers, scene):
    meta = helpers.make_metadata(32, (4, 8), translation="site")
    # the codes are encoded for the 320x240 frames the camera delivers, with K scaled to them
    cam = CameraIntrinsics(K=K, dist=[-0.2, 0.05, 0.0, 0.0, 0.0], width=640, height=480)
    K_small = cam.scaled_to(320, 240).K
    boxes = [tuple(v / 2 for v in b) for b in scene["box"]]
    table = np.stack(
        [code_for(R, t, K_small, b, meta.crop_scale) for R, t, b in zip(scene["R"], scene["t"], boxes)]
    )
    pipe = PosePipeline(PoseSession(model_factory(table, meta)), cam)
    frame = Frame(image=np.zeros((240, 320, 3), np.uint8), index=0, timestamp=0.0, capture_ms=1.5)
    poses = pipe.process(frame, [(8, boxes[1]), (4, boxes[0])])
    assert [p.obj_id for p in poses] == [8, 4]
    for pose, i in zip(poses, (1, 0)):
        assert pose.valid
        np.testing.assert_allclose(pose.R, scene["R"][i], atol=1e-6)
        np.testing.assert_allclose(pose.t, scene["t"][i], atol=1e-6)
    np.testing.assert_allclose(pipe.last_K, K_small)
    assert pipe.last_image.shape == (240, 320, 3)
    timings = pipe.last_timings
    assert timings.capture == 1.5 and timings.inference > 0 and timings.preprocess > 0
    assert pipe.stats.frames == 1 and pipe.stats.crops == 2
    assert "1 frames, 2 crops" in pipe.stats.summary() and pipe.stats.fps > 0


def test_the_whole_frame_is_undistorted_only_when_shown(model_factory, helpers, scene, monkeypatch):
    """Poses need only the crops undistorted; `last_image` (Rerun, overlays) undistorts the whole
    frame on its first read, once per frame, and gives what `Undistorter` gives."""
    from runtime import preprocess

    meta = helpers.make_metadata(32, (4,), translation="site")
    cam = CameraIntrinsics(K=K, dist=[-0.2, 0.05, 0.0, 0.0, 0.0], width=640, height=480)
    table = code_for(scene["R"][0], scene["t"][0], K, scene["box"][0], meta.crop_scale)[None]
    pipe = PosePipeline(PoseSession(model_factory(table, meta)), cam)
    calls = []
    whole = preprocess.Undistorter.__call__
    monkeypatch.setattr(preprocess.Undistorter, "__call__", lambda self, im: calls.append(1) or whole(self, im))
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    (pose,) = pipe.process(image, [(4, scene["box"][0])])
    assert pose.valid and calls == [] and pipe.last_size == (640, 480)
    np.testing.assert_array_equal(pipe.last_image, preprocess.Undistorter(cam)(image))
    assert pipe.last_image is pipe.last_image  # cached
    assert len(calls) == 2  # one for the pipeline's frame, one for the reference
    other = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    pipe.process(other, [(4, scene["box"][0])])
    assert len(calls) == 2  # a new frame: nothing undistorted until it is shown
    np.testing.assert_array_equal(pipe.last_image, preprocess.Undistorter(cam)(other))


def test_absolute_mode_ignores_the_box(model_factory, helpers, scene):
    meta = helpers.make_metadata(16, (1,), translation="absolute")
    R, t = scene["R"][0], scene["t"][0]
    table = np.concatenate([R.reshape(-1), t])[None]
    cam = CameraIntrinsics(K=K, width=640, height=480)
    pipe = PosePipeline(PoseSession(model_factory(table, meta)), cam)
    image = np.zeros((480, 640, 3), np.uint8)
    for boxes in (None, [(1, scene["box"][0])], [(1, scene["box"][1])]):
        (pose,) = pipe.process(image, boxes)
        np.testing.assert_allclose(pose.t, t, atol=1e-6)
    assert pose.box == scene["box"][1]
    assert pipe.process(image, []) == []


def test_probe_model_sees_rgb_normalized_crop(model_factory, helpers):
    # translation codes = channel means of the input crop; absolute mode passes them through
    meta = helpers.make_metadata(32, (1,), translation="absolute", crop_scale=1.0, colour="RGB")
    table = np.concatenate([np.eye(3).reshape(-1), np.zeros(3)])[None]
    pipe = PosePipeline(PoseSession(model_factory(table, meta, kind="probe")), None)
    image = np.zeros((120, 160, 3), np.uint8)
    bgr = (250, 100, 20)
    image[60:100, 100:140] = bgr
    frame = Frame(image=image, index=0, timestamp=0.0, K=K)
    (pose,) = pipe.process(frame, [(1, (100, 60, 40, 40))])
    rgb = np.array(bgr[::-1]) / 255.0
    expected = (rgb - np.array(meta.mean)) / np.array(meta.std)
    np.testing.assert_allclose(pose.t, expected, atol=1e-5)
    np.testing.assert_allclose(pipe.last_K, K)  # the frame's own K, with no intrinsics given
    # the same pixels through a BGR model land in the other channel order
    meta_bgr = helpers.make_metadata(32, (1,), translation="absolute", crop_scale=1.0, colour="BGR",
                                     mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0))
    pipe = PosePipeline(PoseSession(model_factory(table, meta_bgr, kind="probe")), None)
    (pose,) = pipe.process(frame, [(1, (100, 60, 40, 40))])
    np.testing.assert_allclose(pose.t, np.array(bgr) / 255.0, atol=1e-5)


def test_nan_model_output_is_flagged_not_returned(model_factory, helpers):
    meta = helpers.make_metadata(16, (1, 2), translation="absolute")
    table = np.array([[1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 1.0], [np.nan] * 12])
    pipe = PosePipeline(PoseSession(model_factory(table, meta)), CameraIntrinsics(K=K, width=640, height=480))
    a, b = pipe.process(np.zeros((480, 640, 3), np.uint8), [(1, (0, 0, 50, 50)), (2, (60, 60, 50, 50))])
    assert a.valid and not b.valid and "NaN" in b.reason


def test_pipeline_refusals(model_factory, helpers):
    meta = helpers.make_metadata(16, (1, 2))
    pipe = PosePipeline(PoseSession(model_factory(np.zeros((2, 12)), meta)), None)
    image = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(PoselectrError, match="knows 2 objects"):
        pipe.process(Frame(image, 0, 0.0, K=K), None)
    with pytest.raises(MetadataError, match="object id 3 is not one this model knows"):
        pipe.process(Frame(image, 0, 0.0, K=K), [(3, (0, 0, 5, 5))])
    with pytest.raises(PoselectrError, match="no camera intrinsics"):
        pipe.process(image, [(1, (0, 0, 5, 5))])
    cam = CameraIntrinsics(K=K, width=640, height=480)
    pipe = PosePipeline(PoseSession(model_factory(np.zeros((2, 12)), meta)), cam)
    with pytest.raises(PoselectrError, match="aspect ratio"):
        pipe.process(np.zeros((360, 640, 3), np.uint8), [(1, (0, 0, 5, 5))])


def test_a_crop_geometry_model_is_fed_each_crops_ray_and_size(model_factory, helpers):
    from runtime.geometry import crop_geometry, decode_translation

    meta = helpers.make_metadata(32, (4, 8), crop_geometry=True)
    table = np.hstack([np.tile(np.eye(3).reshape(1, 9), (2, 1)), np.zeros((2, 3))])
    pipe = PosePipeline(PoseSession(model_factory(table, meta, kind="geometry")), None)
    K_half = np.diag([0.5, 0.5, 1.0]) @ K  # the camera of these 320x240 frames
    frame = Frame(image=np.zeros((240, 320, 3), np.uint8), index=0, timestamp=0.0, K=K_half)
    boxes = [(8, (10.0, 20.0, 40.0, 30.0)), (4, (200.0, 150.0, 60.0, 80.0))]
    poses = pipe.process(frame, boxes)
    for pose, (_, box) in zip(poses, boxes):
        square = square_box(*box, meta.crop_scale)
        code = crop_geometry(frame.K, square)  # what the graph was fed: it returns it as the codes
        np.testing.assert_allclose(pose.t, decode_translation(code.astype(np.float64), frame.K, square), atol=1e-6)
    assert poses[0].t[0] < 0 < poses[1].t[0]  # left and right of the principal point
