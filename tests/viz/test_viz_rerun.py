"""RerunLogger: write an .rrd, read it back with rerun's own reader, compare with what was logged."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from runtime.metadata import ObjectInfo  # noqa: E402
from runtime.postprocess import Pose  # noqa: E402
from runtime.sources import GroundTruthPose  # noqa: E402
from viz.rerun_log import (  # noqa: E402
    RerunLogger,
    RerunModeError,
    corner_add,
    parse_mode,
    track_colour,
)

K = np.array([[520.0, 0.0, 318.0], [0.0, 515.0, 242.0], [0.0, 0.0, 1.0]])
CAN = ObjectInfo(5, "can", 0.13, False, (-0.04, -0.05, -0.03), (0.08, 0.10, 0.06))
DUCK = ObjectInfo(9, "duck", 0.10, True, (-0.04, -0.04, -0.04), (0.08, 0.08, 0.08))
OBJECTS = [CAN, DUCK]
N_FRAMES = 4


def _Pose(obj_id: int, name: str, R: np.ndarray, t: np.ndarray, score: float = 1.0) -> Pose:
    """The runtime's own Pose, as the pipeline hands it to the visualizers."""
    return Pose(obj_id, name, np.asarray(R, float), np.asarray(t, float), None, (0.0, 0.0, 1.0),
                score)


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))[0]


def _image(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    img = cv2.resize(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (640, 480),
                     interpolation=cv2.INTER_LINEAR)  # smooth, so JPEG keeps it close
    img[:, :, 0] = 200  # a strong blue channel in BGR: a swapped RGB/BGR would show as red
    return img


def _gt(i: int) -> list[GroundTruthPose]:
    # What a frame source with ground truth yields: no name, the logger takes the object's.
    return [
        GroundTruthPose(5, _rot(0.3, -0.2, 0.1 * i), np.array([0.02 * i, -0.01, 0.5])),
        GroundTruthPose(9, _rot(0.0, 0.4, 0.0), np.array([-0.1, 0.05, 0.6 + 0.01 * i])),
    ]


def _estimate(i: int, offset: float) -> list[Pose]:
    # Translation-only errors, so the box-corner ADD equals |offset| exactly.
    names = {o.obj_id: o.name for o in OBJECTS}
    return [_Pose(g.obj_id, names[g.obj_id], g.R, g.t + np.array([offset, 0.0, 0.0]), 0.9)
            for g in _gt(i)]


def _column(store, entity: str, component: str) -> dict[int, object]:
    """frame -> the component's value at that frame (rows where it was logged).

    A Clear shows up as an empty list in the data columns of its frame; those rows are dropped.
    """
    table = store.reader(index="frame", contents=entity,
                         include_tombstone_columns=True).to_arrow_table()
    name = f"{entity}:{component}"
    if name not in table.column_names:
        return {}
    frames = table.column("frame").to_pylist()
    return {f: v for f, v in zip(frames, table.column(name).to_pylist()) if v not in (None, [])}


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    with RerunLogger(f"save:{path}", recording_id="test-run") as log:
        for i in range(N_FRAMES):
            img = _image(i)
            log.log_frame(i, img, K, _estimate(i, 0.004), OBJECTS,
                          timings={"infer": 6.0 + i, "postprocess": 0.5}, gt_poses=_gt(i),
                          track="onnx_fp32")
            poses = _estimate(i, -0.010)
            if i == 2:
                # The int8 track's duck output is not a pose in frame 2 (the runtime marks it
                # invalid with NaN R, t): it must read as lost, not be drawn or scored.
                d = poses[1]
                poses[1] = Pose(d.obj_id, d.name, np.full((3, 3), np.nan), np.full(3, np.nan),
                                None, (0.0, 0.0, 1.0), valid=False, reason="behind the camera")
            log.log_frame(i, img, K, poses, OBJECTS, timings={"infer": 2.0 + i},
                          gt_poses=_gt(i), track="onnx_int8")
    assert log.closed
    return RrdReader(path).stream().collect()


def test_entities_exist(recording) -> None:
    paths = set(recording.schema().entity_paths())
    for track in ("gt", "onnx_fp32", "onnx_int8"):
        for name in ("can", "duck"):
            assert f"/world/camera/{track}/{name}" in paths
            assert f"/world/camera/{track}/{name}/axes" in paths
            assert f"/world/camera/image/{track}/{name}" in paths
    for p in ("/world", "/world/camera/image", "/metrics/fps",
              "/metrics/latency_ms/onnx_fp32/infer", "/metrics/latency_ms/onnx_int8/infer",
              "/metrics/add_mm/onnx_int8/can", "/metrics/add_mm/onnx_fp32/duck"):
        assert p in paths, p
    assert "/metrics/add_mm/gt/can" not in paths  # ground truth has no error against itself


def test_translations_and_rotations_are_what_was_logged(recording) -> None:
    for track, offset in (("gt", 0.0), ("onnx_fp32", 0.004), ("onnx_int8", -0.010)):
        ent = f"/world/camera/{track}/can"
        trans = _column(recording, ent, "Transform3D:translation")
        mats = _column(recording, ent, "Transform3D:mat3x3")
        assert sorted(trans) == list(range(N_FRAMES))
        for i in range(N_FRAMES):
            g = _gt(i)[0]
            assert np.allclose(trans[i][0], g.t + [offset, 0, 0], atol=1e-6)
            # Rerun stores 3x3 matrices column-major.
            assert np.allclose(np.reshape(mats[i][0], (3, 3), order="F"), g.R, atol=1e-6)
    half = _column(recording, "/world/camera/gt/can", "Boxes3D:half_sizes")
    centre = _column(recording, "/world/camera/gt/can", "Boxes3D:centers")
    assert np.allclose(half[0][0], [0.04, 0.05, 0.03]) and np.allclose(centre[0][0], [0, 0, 0])


def test_tracks_have_distinct_colours(recording) -> None:
    colours = {
        track: _column(recording, f"/world/camera/{track}/can", "Boxes3D:colors")[0][0]
        for track in ("gt", "onnx_fp32", "onnx_int8")
    }
    assert len(set(colours.values())) == 3
    r, g, b = track_colour("onnx_int8")
    assert colours["onnx_int8"] == (r << 24) | (g << 16) | (b << 8) | 255  # packed RGBA


def test_scalars_are_what_was_logged(recording) -> None:
    lat = _column(recording, "/metrics/latency_ms/onnx_fp32/infer", "Scalars:scalars")
    assert {f: v[0] for f, v in lat.items()} == {i: 6.0 + i for i in range(N_FRAMES)}
    lat8 = _column(recording, "/metrics/latency_ms/onnx_int8/infer", "Scalars:scalars")
    assert {f: v[0] for f, v in lat8.items()} == {i: 2.0 + i for i in range(N_FRAMES)}
    for track, offset in (("onnx_fp32", 4.0), ("onnx_int8", 10.0)):
        add = _column(recording, f"/metrics/add_mm/{track}/can", "Scalars:scalars")
        assert sorted(add) == list(range(N_FRAMES))
        assert np.allclose([v[0] for v in add.values()], offset, atol=1e-9)
    duck8 = _column(recording, "/metrics/add_mm/onnx_int8/duck", "Scalars:scalars")
    assert sorted(duck8) == [0, 1, 3]  # nothing to score where the track lost the object
    fps = _column(recording, "/metrics/fps", "Scalars:scalars")
    assert sorted(fps) == list(range(1, N_FRAMES)) and all(v[0] > 0 for v in fps.values())


def test_lost_object_is_cleared_and_reappears(recording) -> None:
    ent = "/world/camera/onnx_int8/duck"
    cleared = _column(recording, ent, "Clear:is_recursive")
    assert sorted(cleared) == [2]
    assert sorted(_column(recording, ent, "Transform3D:translation")) == [0, 1, 3]
    assert sorted(_column(recording, "/world/camera/image/onnx_int8/duck", "Clear:is_recursive")) == [2]
    # flat clears (recursive ones are deprecated): the pose's axes are cleared as their own entity
    assert sorted(_column(recording, ent + "/axes", "Clear:is_recursive")) == [2]


def test_image_and_camera(recording) -> None:
    blobs = _column(recording, "/world/camera/image", "EncodedImage:blob")
    media = _column(recording, "/world/camera/image", "EncodedImage:media_type")
    assert sorted(blobs) == list(range(N_FRAMES))  # one image per frame although two tracks
    assert media[0] == ["image/jpeg"]
    decoded = cv2.imdecode(np.asarray(blobs[1][0], dtype=np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (480, 640, 3)
    assert np.abs(decoded.astype(int) - _image(1).astype(int)).mean() < 3.0
    pin = _column(recording, "/world/camera/image", "Pinhole:image_from_camera")
    res = _column(recording, "/world/camera/image", "Pinhole:resolution")
    assert sorted(pin) == [0]  # the camera did not change, so it is logged once
    assert np.allclose(np.reshape(pin[0][0], (3, 3), order="F"), K)
    assert np.allclose(res[0][0], [640, 480])
    strips = _column(recording, "/world/camera/image/onnx_fp32/can", "LineStrips2D:strips")
    assert len(strips[0]) == 12  # the 12 box edges, each one strip
    assert all(0 < u < 640 and 0 < v < 480 for s in strips[0] for u, v in s)


def test_max_fps_skips_images_but_not_scalars(tmp_path: Path) -> None:
    path = tmp_path / "slow.rrd"
    # 1e-3 fps: after the first frame no other frame is due within this test.
    with RerunLogger(f"save:{path}", max_fps=1e-3, jpeg_quality=None) as log:
        for i in range(3):
            log.log_frame(i, _image(i), K, _estimate(i, 0.0)[:1], OBJECTS,
                          timings={"infer": float(i)}, track="pytorch")
    store = RrdReader(path).stream().collect()
    raw = _column(store, "/world/camera/image", "Image:buffer")
    assert sorted(raw) == [0]
    fmt = _column(store, "/world/camera/image", "Image:format")[0][0]
    assert (fmt["width"], fmt["height"]) == (640, 480)
    rgb = np.asarray(raw[0][0], dtype=np.uint8).reshape(480, 640, 3)
    assert np.array_equal(rgb, cv2.cvtColor(_image(0), cv2.COLOR_BGR2RGB))  # lossless, RGB
    lat = _column(store, "/metrics/latency_ms/pytorch/infer", "Scalars:scalars")
    assert sorted(lat) == [0, 1, 2]
    assert sorted(_column(store, "/world/camera/pytorch/can", "Transform3D:translation")) == [0, 1, 2]
    assert sorted(_column(store, "/world/camera/image/pytorch/can", "LineStrips2D:strips")) == [0]


def test_caller_add_replaces_corner_add(tmp_path: Path) -> None:
    path = tmp_path / "add.rrd"
    with RerunLogger(f"save:{path}", blueprint=False) as log:
        log.log_frame(0, _image(0), K, _estimate(0, 0.02), OBJECTS, gt_poses=_gt(0),
                      add_mm={"can": 1.5})
    store = RrdReader(path).stream().collect()
    assert _column(store, "/metrics/add_mm/estimate/can", "Scalars:scalars")[0] == [1.5]
    assert np.isclose(_column(store, "/metrics/add_mm/estimate/duck", "Scalars:scalars")[0][0], 20.0)


def test_corner_add() -> None:
    R = _rot(0.2, 0.1, -0.3)
    t = np.array([0.0, 0.0, 0.5])
    assert corner_add(CAN, R, t + [0.003, -0.004, 0], R, t) == pytest.approx(0.005)
    # The duck's box is centred: a 90 degree turn about its z maps its corners onto each other,
    # which ADD-S (symmetric) forgives and ADD would not.
    Rz = R @ _rot(0, 0, np.pi / 2)  # about the model z axis
    assert corner_add(DUCK, Rz, t, R, t) == pytest.approx(0.0, abs=1e-12)
    asym = ObjectInfo(1, "x", 0.1, False, DUCK.bbox_min, DUCK.bbox_size)
    assert corner_add(asym, Rz, t, R, t) > 0.03


@pytest.mark.parametrize("scipy", [True, False])
def test_corner_add_is_add_and_add_s_on_the_box_corners(monkeypatch, scipy: bool) -> None:
    # the shared metric on the corners, with scipy's k-d tree and without it (a viz-only install)
    if not scipy:
        monkeypatch.setitem(sys.modules, "scipy.spatial", None)
    rng = np.random.default_rng(0)
    for obj in (CAN, DUCK):
        c = np.array(obj.corners())
        for _ in range(20):
            R, R_gt = _rot(*rng.normal(size=3)), _rot(*rng.normal(size=3) * 0.2)
            t, t_gt = rng.normal(size=3) * 0.01 + [0, 0, 0.5], np.array([0.0, 0.0, 0.5])
            est, gt = c @ R.T + t, c @ R_gt.T + t_gt
            if obj.symmetric:  # ADD-S: each ground-truth corner to its nearest estimated corner
                want = np.linalg.norm(gt[:, None] - est[None], axis=2).min(axis=1).mean()
            else:
                want = np.linalg.norm(est - gt, axis=1).mean()
            assert corner_add(obj, R, t, R_gt, t_gt) == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_modes_and_errors(tmp_path: Path) -> None:
    assert parse_mode("spawn") == ("spawn", None)
    assert parse_mode("save:out/run.rrd") == ("save", "out/run.rrd")
    assert parse_mode("connect") == ("connect", None)
    url = "rerun+http://10.0.0.2:9876/proxy"
    assert parse_mode(f"connect:{url}") == ("connect", url)
    for bad in ("", "save", "save:", "spawn:x", "file:a.rrd"):
        with pytest.raises(RerunModeError):
            parse_mode(bad)
    with pytest.raises(RerunModeError, match="does not exist"):
        RerunLogger(f"save:{tmp_path / 'missing' / 'a.rrd'}")
    with pytest.raises(RerunModeError, match="is a folder; give a file path"):
        RerunLogger(f"save:{tmp_path}")
    with pytest.raises(RerunModeError, match="cannot connect to the Rerun viewer at 'garbage'"):
        RerunLogger("connect:garbage")
    with pytest.raises(RerunModeError, match="max_fps"):
        RerunLogger(f"save:{tmp_path / 'a.rrd'}", max_fps=0)
    with RerunLogger(f"save:{tmp_path / 'b.rrd'}") as log:
        with pytest.raises(ValueError, match="object id 77"):
            log.log_frame(0, _image(0), K, [_Pose(77, "ghost", np.eye(3), np.ones(3))], OBJECTS)


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # still open: no footer yet
def test_saving_has_the_frames_on_disk_every_flush_tick(tmp_path: Path) -> None:
    """A killed saving run keeps what it logged up to the last tick, not only at close."""
    import time

    path = tmp_path / "live.rrd"
    log = RerunLogger(f"save:{path}", flush_tick_s=0.05, blueprint=False)
    try:
        for i in range(4):
            log.log_frame(i, _image(i), K, _estimate(i, 0.0), OBJECTS, track="onnx_int8")
            time.sleep(0.08)
        log.log_frame(4, _image(4), K, _estimate(4, 0.0), OBJECTS, track="onnx_int8")
        # Read the file while the logger is still open: frames 0..3 must be in it already.
        store = RrdReader(path).stream().collect()
        on_disk = sorted(_column(store, "/world/camera/onnx_int8/can", "Transform3D:translation"))
        assert on_disk[:4] == [0, 1, 2, 3]
    finally:
        log.close()


def test_saving_waits_for_the_file_each_tick_and_survives_a_slow_one(tmp_path: Path) -> None:
    """The backpressure that bounds memory on a starved CPU: a bounded wait per tick; a wait
    that times out is counted and logging goes on (close() still flushes everything)."""
    import time

    path = tmp_path / "drain.rrd"
    log = RerunLogger(f"save:{path}", flush_tick_s=0.05, blueprint=False)
    real, waits = log.rec.flush, []

    def flush(*, timeout_sec: float = 1e38) -> None:
        waits.append(timeout_sec)
        if len(waits) == 1:
            raise RuntimeError("flush timeout")  # what rerun raises when the sink is behind
        real(timeout_sec=timeout_sec)

    log.rec.flush = flush
    for i in range(5):
        log.log_frame(i, _image(i), K, _estimate(i, 0.0), OBJECTS, track="onnx_int8")
        time.sleep(0.06)
    assert len(waits) >= 3 and all(w < 60 for w in waits)  # bounded, once per tick
    assert log.drain_timeouts == 1
    log.close()
    store = RrdReader(path).stream().collect()
    assert sorted(_column(store, "/world/camera/onnx_int8/can", "Transform3D:translation")) == [
        0, 1, 2, 3, 4]

