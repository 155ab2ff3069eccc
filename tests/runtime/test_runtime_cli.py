"""`poselectr run`: folders and videos in, poses out as text and JSON lines; viz glue."""

from __future__ import annotations

import argparse
import json
import re
import sys

import cv2
import numpy as np
import pytest

from runtime.commands import run as cli
from runtime.errors import PoselectrError
from runtime.geometry import encode_translation, square_box
from runtime.intrinsics import CameraIntrinsics, save_opencv
from runtime.metadata import MetadataError

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
BOX1 = (380.0, 180.0, 80.0, 70.0)
BOX2 = (100.0, 250.0, 60.0, 60.0)


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return cli.run(parser.parse_args(argv))


@pytest.fixture
def setup(tmp_path, helpers):
    """A 3-frame folder, a distorted camera file, and a 2-object model with known poses."""
    meta = helpers.make_metadata(32, (1, 2), translation="site")
    R1, t1 = helpers.rotation(0.4, -0.2, 1.3), np.array([0.06, -0.02, 0.7])
    R2, t2 = helpers.rotation(-2.0, 0.9, 0.1), np.array([-0.10, 0.05, 1.1])
    # the model answers object 1 with the code of pose 1 in BOX1, object 2 with pose 2 in BOX2
    table = np.stack([
        np.concatenate([R.reshape(-1), encode_translation(t, K, square_box(*b, meta.crop_scale))])
        for R, t, b in ((R1, t1, BOX1), (R2, t2, BOX2))
    ])
    model = helpers.build_model(tmp_path / "m.onnx", table, meta)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / f"{i:04d}.png"), np.full((480, 640, 3), 40 * i, np.uint8))
    cam = tmp_path / "cam.yaml"
    save_opencv(CameraIntrinsics(K=K, dist=[-0.1, 0.02, 0, 0, 0], width=640, height=480), cam)
    return dict(model=str(model), frames=str(frames), cam=str(cam), tmp=tmp_path,
                poses={1: (R1, t1), 2: (R2, t2)}, helpers=helpers)


def read_jsonl(path):
    return [json.loads(line) for line in open(path)]


def test_json_lines_carry_the_known_poses(setup, capsys):
    out = setup["tmp"] / "poses.jsonl"
    rc = run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                  "--box", "1," + ",".join(str(v) for v in BOX1), "--json-out", str(out), "-q",
                  "--no-track"])
    assert rc == 0
    records = read_jsonl(out)
    assert [r["frame"] for r in records] == [0, 1, 2]
    R1, t1 = setup["poses"][1]
    for r in records:
        (p,) = r["poses"]
        assert p["obj_id"] == 1 and p["valid"] and p["name"] == "obj_000001"
        np.testing.assert_allclose(p["R"], R1, atol=1e-6)
        np.testing.assert_allclose(p["t"], t1, atol=1e-6)
        assert set(r["timings_ms"]) == {"capture_ms", "preprocess_ms", "inference_ms",
                                        "postprocess_ms", "total_ms"}
        assert r["path"].endswith(f"{r['frame']:04d}.png")
    err = capsys.readouterr().err
    assert re.search(r"3 frames, 3 crops; mean ms: capture [\d.]+ \| preprocess [\d.]+ \| "
                     r"inference [\d.]+ \| postprocess [\d.]+; [\d.]+ FPS", err)


def test_boxes_file_per_frame_and_default(setup, capsys):
    boxes = setup["tmp"] / "boxes.json"
    boxes.write_text(json.dumps({
        "*": [{"obj_id": 1, "bbox": list(BOX1)}],
        "1": [{"obj_id": 2, "bbox": list(BOX2), "score": 0.5}, {"obj_id": 1, "bbox": list(BOX1)}],
        "2": [],
    }))
    rc = run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                  "--boxes", str(boxes), "--json-out", "-", "--no-track"])
    assert rc == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [[p["obj_id"] for p in r["poses"]] for r in records] == [[1], [2, 1], []]
    assert "tracks" not in records[0]
    p2 = records[1]["poses"][0]
    assert p2["score"] == 0.5
    np.testing.assert_allclose(p2["t"], setup["poses"][2][1], atol=1e-6)


def test_tracking_is_on_when_boxes_are_given(setup, capsys):
    """The box starts a track: later frames crop where the last pose puts the object (here the
    table model's fixed pose, so the track settles on that pose's box), not at the given box."""
    rrd = setup["tmp"] / "track.rrd"
    rc = run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                  "--box", "1," + ",".join(str(v) for v in BOX1), "--json-out", "-",
                  "--rerun", f"save:{rrd}"])
    assert rc == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    # (the table model answers one code whatever the crop, so its pose moves with the box; a
    # real model's would not: only the first two frames' states say something here)
    assert [r["tracks"][0]["state"] for r in records[:2]] == ["tracking"] * 2
    assert records[0]["poses"][0]["box"] == list(BOX1)
    assert records[1]["poses"][0]["box"] != list(BOX1)
    # frame 1's box is centred where frame 0's pose puts the object's 3D box centre
    import runtime.session as session
    from runtime.geometry import project_points

    meta = session.PoseSession(setup["model"]).metadata
    R, t = np.array(records[0]["poses"][0]["R"]), np.array(records[0]["poses"][0]["t"])
    o = meta.objects[0]
    centre = np.asarray(o.bbox_min) + 0.5 * np.asarray(o.bbox_size)
    uv = project_points(centre[None], R, t, CameraIntrinsics.load(setup["cam"]).K)[0]
    x, y, w, h = records[1]["poses"][0]["box"]
    np.testing.assert_allclose([x + w / 2, y + h / 2], uv, atol=1e-2)
    from rerun.chunk import RrdReader

    paths = set(RrdReader(rrd).stream().collect().schema().entity_paths())
    assert {"/metrics/tracking/obj_000001", "/world/camera/image/tracker/obj_000001"} <= paths


def test_track_appearance_reaches_the_tracker_with_the_frames(setup, monkeypatch):
    import runtime.tracking as tracking

    seen = []
    update = tracking.PoseTracker.update

    def spy(self, poses, K, width, height, image=None):
        seen.append((self.config.max_appearance, None if image is None else image.shape))
        return update(self, poses, K, width, height, image=image)

    monkeypatch.setattr(tracking.PoseTracker, "update", spy)
    rc = run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                  "--box", "1," + ",".join(str(v) for v in BOX1), "-q", "--track-appearance", "0.3"])
    assert rc == 0 and seen and all(a == 0.3 and shape is not None and shape[2] == 3 for a, shape in seen)
    with pytest.raises(PoselectrError, match=r"--track-appearance\) is a Hellinger distance in"):
        run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                 "--box", "1," + ",".join(str(v) for v in BOX1), "-q", "--track-appearance", "2"])


def test_track_without_a_box_is_refused(setup, capsys):
    with pytest.raises(PoselectrError, match="--track needs a box to start from"):
        run_cli(["--model", setup["model"], "--source", setup["frames"], "--track"])


def test_printed_poses(setup, capsys):
    rc = run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                  "--box", "2," + ",".join(str(v) for v in BOX2), "--max-frames", "2"])
    assert rc == 0
    out = capsys.readouterr().out
    assert out.count("pose(s)") == 2
    assert "frame 1: 1 pose(s)" in out and "frame 2" not in out
    assert "obj 2 (obj_000002): t = [-0.1000  0.0500  1.1000] m" in out


def test_whole_frame_for_a_single_object_model(tmp_path, helpers, setup):
    meta = helpers.make_metadata(16, (5,), translation="absolute")
    model = helpers.build_model(tmp_path / "one.onnx", np.r_[np.eye(3).ravel(), 0.0, 0.0, 0.4][None], meta)
    out = tmp_path / "p.jsonl"
    assert run_cli(["--model", str(model), "--source", setup["frames"], "--intrinsics", setup["cam"],
                    "--json-out", str(out), "-q"]) == 0
    (p,) = read_jsonl(out)[0]["poses"]
    assert p["obj_id"] == 5 and p["box"] is None and p["crop"] == [320.0, 240.0, 640.0]


def test_bop_scene_camera_takes_the_size_from_the_frames(tmp_path, setup):
    bop = tmp_path / "scene_camera.json"
    bop.write_text(json.dumps({"0": {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}}))
    out = tmp_path / "p.jsonl"
    assert run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", str(bop),
                    "--box", "1," + ",".join(str(v) for v in BOX1), "--json-out", str(out), "-q"]) == 0
    np.testing.assert_allclose(read_jsonl(out)[0]["poses"][0]["t"], setup["poses"][1][1], atol=1e-6)


def test_refusals(setup):
    base = ["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"]]
    with pytest.raises(PoselectrError, match="knows 2 objects \\(1, 2\\); say which is where"):
        run_cli(base)
    # checked before the source opens: a missing source would otherwise be the error
    with pytest.raises(MetadataError, match="object id 9"):
        run_cli(["--model", setup["model"], "--source", "/nonexistent", "--box", "9,0,0,5,5"])
    with pytest.raises(PoselectrError, match="frame 0: box .* outside the 640x480 frame"):
        run_cli(base + ["--box", "1,700,10,20,20"])
    with pytest.raises(PoselectrError, match="--box takes OBJ_ID,x,y,w,h"):
        run_cli(base + ["--box", "1,2,3"])
    # before the source opens too: the missing source is not the first problem named
    with pytest.raises(PoselectrError, match="no camera intrinsics: pass --intrinsics FILE"):
        run_cli(["--model", setup["model"], "--source", "/nonexistent", "--box", "1,0,0,5,5"])


def test_missing_viz_names_the_extra(setup, monkeypatch):
    base = ["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
            "--box", "1,0,0,50,50"]
    monkeypatch.setitem(sys.modules, "viz.rerun_log", None)
    monkeypatch.setitem(sys.modules, "viz.overlay", None)
    with pytest.raises(PoselectrError, match=r"--rerun needs .*pip install poselectr\[viz\]"):
        run_cli(base + ["--rerun", "spawn"])
    with pytest.raises(PoselectrError, match=r"--show/--save-video needs .*pip install poselectr\[viz\]"):
        run_cli(base + ["--save-video", str(setup["tmp"] / "o.mp4")])


def test_missing_rerun_sdk_names_the_extra(setup, monkeypatch):
    pytest.importorskip("viz.rerun_log")
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(PoselectrError, match=r"rerun is not installed\): pip install poselectr\[viz\]"):
        run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                 "--box", "1,0,0,50,50", "--rerun", "save:" + str(setup["tmp"] / "x.rrd")])


def test_save_video_with_overlay(setup):
    pytest.importorskip("viz.overlay")
    video = setup["tmp"] / "videos" / "out.avi"  # its folder is made
    assert run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                    "--box", "1," + ",".join(str(v) for v in BOX1), "--save-video", str(video), "-q"]) == 0
    cap = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    assert len(frames) == 3 and frames[0].shape == (480, 640, 3)
    # frame 0 is black: anything bright is the drawn pose
    assert (frames[0].max(axis=2) > 100).sum() > 100


def test_rerun_recording(setup):
    pytest.importorskip("viz.rerun_log")
    rrd = setup["tmp"] / "run.rrd"
    assert run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                    "--box", "1," + ",".join(str(v) for v in BOX1), "--rerun", f"save:{rrd}", "-q",
                    "--no-track"]) == 0
    assert rrd.stat().st_size > 1000
    # The recording holds the poses the runtime computed, at every frame.
    from rerun.chunk import RrdReader

    store = RrdReader(rrd).stream().collect()
    R1, t1 = setup["poses"][1]
    hits = 0
    for ent in store.schema().entity_paths():
        if not ent.startswith("/world/camera/") or not ent.endswith("/obj_000001"):
            continue
        table = store.reader(index="frame", contents=ent).to_arrow_table()
        if f"{ent}:Transform3D:translation" not in table.column_names:
            continue
        trans = [v for v in table.column(f"{ent}:Transform3D:translation").to_pylist() if v]
        mats = [v for v in table.column(f"{ent}:Transform3D:mat3x3").to_pylist() if v]
        assert len(trans) == len(mats) == 3
        for tr, m in zip(trans, mats):
            np.testing.assert_allclose(tr[0], t1, atol=1e-5)
            np.testing.assert_allclose(np.reshape(m[0], (3, 3), order="F"), R1, atol=1e-5)
        hits += 1
    assert hits == 1


@pytest.mark.skipif("NONE" not in cv2.getBuildInformation().split("GUI:")[1][:40],
                    reason="OpenCV here has a GUI")
def test_show_on_headless_opencv_explains(setup):
    pytest.importorskip("viz.overlay")
    with pytest.raises(PoselectrError, match="--show needs OpenCV with GUI support"):
        run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                 "--box", "1,0,0,50,50", "--show", "-q"])


def test_wired_into_poselectr_cli(setup, capsys):
    from poselectr.cli import main

    rc = main(["run", "--model", str(setup["tmp"] / "missing.onnx"), "--source", setup["frames"]])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: model file {setup['tmp'] / 'missing.onnx'} does not exist"]


@pytest.mark.parametrize("name, words", [("o.mkv", "ending in .mp4 or .avi"), ("", "is a folder")])
def test_save_video_path_is_refused_before_the_source_opens(setup, monkeypatch, name, words):
    import runtime.sources

    def no_source(*a, **k):
        raise AssertionError("the source was opened before the output path was checked")

    monkeypatch.setattr(runtime.sources, "open_source", no_source)
    with pytest.raises(PoselectrError, match=words):
        run_cli(["--model", setup["model"], "--source", setup["frames"], "--intrinsics", setup["cam"],
                 "--box", "1,0,0,50,50", "--save-video", str(setup["tmp"] / name)])
