"""Every way the runtime's inputs go wrong, through `poselectr run` end to end: a broken model,
camera file or source is exit code 2 and one line `error: ...` naming the problem and the fix;
damaged frames are skipped and counted; odd-but-valid input (grey, RGBA, 16-bit, huge frames,
another resolution of the calibrated camera) gives the right poses."""

from __future__ import annotations

import json
import threading
import time
import tracemalloc

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from poselectr.cli import main
from runtime.errors import PoselectrError
from runtime.geometry import encode_translation, square_box
from runtime.intrinsics import CameraIntrinsics, save_opencv
from runtime.pipeline import PosePipeline
from runtime.preprocess import FrameError
from runtime.session import PoseSession
from runtime.sources import CaptureSource

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
BOX = (380.0, 180.0, 80.0, 70.0)
BOX_ARG = "1," + ",".join(str(v) for v in BOX)


@pytest.fixture
def rig(tmp_path, helpers):
    """A one-object site-mode model that answers with the code of a known pose in BOX, a folder
    of 640x480 frames and the camera file they were taken with."""
    meta = helpers.make_metadata(32, (1,), translation="site")
    R, t = helpers.rotation(0.4, -0.2, 1.3), np.array([0.06, -0.02, 0.7])
    code = np.concatenate([R.reshape(-1), encode_translation(t, K, square_box(*BOX, meta.crop_scale))])
    model = helpers.build_model(tmp_path / "model.onnx", code[None], meta)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / f"{i:04d}.png"), np.full((480, 640, 3), 40 * i, np.uint8))
    cam = tmp_path / "cam.yaml"
    save_opencv(CameraIntrinsics(K=K, width=640, height=480), cam)
    return dict(tmp=tmp_path, meta=meta, code=code, model=model, frames=frames, cam=cam, R=R, t=t,
                helpers=helpers)


def run_cli(capsys, *args: str) -> tuple[int, list[str], str]:
    rc = main(["run", *args])
    captured = capsys.readouterr()
    return rc, captured.err.strip().splitlines(), captured.out


def assert_one_line_error(rc, err, *phrases):
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]
    for p in phrases:
        assert p in err[0], (p, err[0])


# --- model files ------------------------------------------------------------------------------

def _model_cases(rig):
    h, tmp, meta, code = rig["helpers"], rig["tmp"], rig["meta"], rig["code"][None]
    good = rig["model"].read_bytes()
    d = json.loads(meta.to_json())

    def meta_json(**change):
        return json.dumps({**d, **change})

    def write(name, data):
        path = tmp / name
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return path

    def model(name, **kw):
        return h.build_model(tmp / name, code, kw.pop("metadata", meta), **kw)

    bad_obj = [{**d["objects"][0], "obj_id": "x"}]
    return {
        # name: (path, phrases the one error line must hold: the problem, and the fix)
        "missing": (tmp / "nope.onnx", ["nope.onnx does not exist"]),
        "a folder": (tmp, ["is not a file"]),
        "empty": (write("empty.onnx", b""), ["is empty"]),
        "truncated": (write("cut.onnx", good[: len(good) // 2]),
                      ["not a loadable ONNX model", "truncated"]),
        "one byte short": (write("short.onnx", good[:-1]), ["not a loadable ONNX model"]),
        "not ONNX (text)": (write("text.onnx", "hello, I am a model"), ["not a loadable ONNX model"]),
        "not ONNX (PNG)": (write("png.onnx", cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes()),
                           ["not a loadable ONNX model"]),
        "no metadata": (model("nometa.onnx", with_metadata=False, extra_props={"author": "x"}),
                        ["no 'poselectr' metadata", "found: author", "export the model with poselectr"]),
        "newer schema": (model("newer.onnx", metadata_json=meta_json(schema_version=6)),
                         ["schema version 6 is not supported", "upgrade the runtime"]),
        "metadata not JSON": (model("notjson.onnx", metadata_json="{oops"),
                              ["not valid JSON", "re-export"]),
        "metadata a list": (model("list.onnx", metadata_json="[1, 2]"),
                            ["must be a JSON object", "re-export"]),
        "metadata without input_size": (
            model("nosize.onnx", metadata_json=json.dumps({k: v for k, v in d.items() if k != "input_size"})),
            ["incomplete or malformed", "input_size", "re-export"]),
        "object id not a number": (model("objid.onnx", metadata_json=meta_json(objects=bad_obj)),
                                   ["incomplete or malformed", "re-export"]),
        "diameter not a number": (
            model("diam.onnx", metadata_json=meta_json(objects=[{**d["objects"][0], "diameter": "big"}])),
            ["incomplete or malformed", "re-export"]),
        "input_size a string": (model("strsize.onnx", metadata_json=meta_json(input_size="32")),
                                ["input_size must be a positive integer", "re-export"]),
        "unknown translation mode": (model("polar.onnx", metadata_json=meta_json(translation="polar")),
                                     ["translation mode 'polar'", "re-export"]),
        "input size disagrees": (model("size.onnx", metadata=h.make_metadata(64, (1,)), graph_size=32),
                                 ["is 32x32 but its metadata says input_size 64", "re-export"]),
    }


MODEL_CASES = ["missing", "a folder", "empty", "truncated", "one byte short", "not ONNX (text)",
               "not ONNX (PNG)", "no metadata", "newer schema", "metadata not JSON",
               "metadata a list", "metadata without input_size", "object id not a number",
               "diameter not a number", "input_size a string", "unknown translation mode",
               "input size disagrees"]


@pytest.mark.parametrize("case", MODEL_CASES)
def test_bad_model_file_is_one_line(rig, capsys, case):
    path, phrases = _model_cases(rig)[case]
    rc, err, out = run_cli(capsys, "--model", str(path), "--source", str(rig["frames"]),
                           "--intrinsics", str(rig["cam"]), "--box", BOX_ARG)
    assert_one_line_error(rc, err, str(path), *phrases)
    assert out == ""  # nothing ran


# --- camera intrinsics ------------------------------------------------------------------------

INTRINSICS_CASES = {
    # name: (file name, content, phrases)
    "missing": ("nope.yaml", None, ["nope.yaml does not exist"]),
    "binary": ("bin.yaml", b"\xff\xfe\x00\x01" * 8, ["not a text file"]),
    "empty": ("empty.yaml", "", ["missing 'image_width'"]),
    "ROS unterminated list": ("ros.yaml", "camera_matrix: [1, 2\nfoo", ["unterminated list"]),
    "ROS 3 numbers for K": ("ros3.yaml", "image_width: 640\nimage_height: 480\ncamera_matrix:\n"
                            "  rows: 3\n  cols: 3\n  data: [1, 2, 3]\n", ["malformed camera_matrix"]),
    "ROS width a word": ("rosw.yaml", "image_width: abc\nimage_height: 480\ncamera_matrix:\n  rows: 3\n"
                         "  cols: 3\n  data: [600, 0, 319.5, 0, 600, 239.5, 0, 0, 1]\n",
                         ["image_width/image_height must be numbers"]),
    "ROS fisheye": ("fish.yaml", "image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n"
                    "  cols: 3\n  data: [600, 0, 319.5, 0, 600, 239.5, 0, 0, 1]\n"
                    "distortion_model: equidistant\ndistortion_coefficients:\n  rows: 1\n  cols: 4\n"
                    "  data: [0, 0, 0, 0]\n", ["'equidistant' is not supported", "cv2.fisheye"]),
    "OpenCV garbage": ("cv.yaml", "%YAML:1.0\n---\n: : :\n[[[\n",
                       ["OpenCV cannot parse it", "poselectr calibrate"]),
    "OpenCV odd layout": ("cv2.yaml", "%YAML:1.0\n---\ncamera_matrix: 3\n",
                          ["unexpected layout", "poselectr calibrate"]),
    "OpenCV XML cut short": ("cv.xml", "<?xml version='1.0'?><opencv_storage><camera_matrix>",
                             ["OpenCV cannot parse it"]),
    "OpenCV without size": ("nosize.yaml", "%YAML:1.0\ncamera_matrix: !!opencv-matrix\n  rows: 3\n"
                            "  cols: 3\n  dt: d\n  data: [600, 0, 319.5, 0, 600, 239.5, 0, 0, 1]\n",
                            ["missing 'image_width'"]),
    "JSON broken": ("cam.json", "{", ["not valid JSON"]),
    "JSON a list": ("list.json", "[1, 2]", ["expected a JSON object"]),
    "BOP cam_K of 2": ("scene_camera.json", json.dumps({"0": {"cam_K": [1, 2]}}), ["cam_K must be 9 numbers"]),
    "BOP cam_K nested": ("sc.json", json.dumps({"0": {"cam_K": [[1]]}, "1": {"cam_K": [[2]]}}),
                         ["different camera matrices"]),
    "BOP width a string": ("camera.json", json.dumps({"fx": 600, "fy": 600, "cx": 319.5, "cy": 239.5,
                                                      "width": "640", "height": 480}),
                           ["image width must be a number of pixels, got '640'"]),
    "BOP zero focal": ("c0.json", json.dumps({"fx": 0, "fy": 600, "cx": 319.5, "cy": 239.5,
                                              "width": 640, "height": 480}),
                       ["focal lengths must be positive"]),
    "other aspect ratio": ("wide.yaml", "wide", ["frame 0: intrinsics are for 640x360 but the frames "
                                                 "are 640x480", "calibrate the camera at this resolution"]),
}


@pytest.mark.parametrize("case", list(INTRINSICS_CASES))
def test_bad_intrinsics_are_one_line(rig, capsys, case):
    name, content, phrases = INTRINSICS_CASES[case]
    path = rig["tmp"] / name
    if content == "wide":
        save_opencv(CameraIntrinsics(K=K, width=640, height=360), path)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", str(rig["frames"]),
                         "--intrinsics", str(path), "--box", BOX_ARG, "-q")
    assert_one_line_error(rc, err, *phrases)


@pytest.mark.parametrize("scale", [2, 0.5])
def test_intrinsics_of_another_resolution_are_scaled(rig, capsys, scale):
    """A camera calibrated at 1280x960 (or 320x240) filming 640x480: K is scaled, poses right."""
    big = CameraIntrinsics(K=K, width=640, height=480)
    K2 = K.copy()
    K2[0, 0] *= scale
    K2[1, 1] *= scale
    K2[0, 2] = (K[0, 2] + 0.5) * scale - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
    other = CameraIntrinsics(K=K2, width=int(640 * scale), height=int(480 * scale))
    np.testing.assert_allclose(other.scaled_to(640, 480).K, big.K, atol=1e-9)
    path = rig["tmp"] / "other.yaml"
    save_opencv(other, path)
    out = rig["tmp"] / "poses.jsonl"
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", str(rig["frames"]),
                         "--intrinsics", str(path), "--box", BOX_ARG, "--json-out", str(out), "-q",
                         "--no-track")
    assert rc == 0, err
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 3
    for r in records:
        (p,) = r["poses"]
        np.testing.assert_allclose(p["t"], rig["t"], atol=1e-6)
        np.testing.assert_allclose(p["R"], rig["R"], atol=1e-6)


# --- outputs ----------------------------------------------------------------------------------

@pytest.mark.parametrize("flag, value, phrases", [
    ("--json-out", "{tmp}/no/such/folder/p.jsonl", ["--json-out: cannot write", "existing folder"]),
    ("--json-out", "{tmp}", ["--json-out: cannot write", "Is a directory"]),
    ("--rerun", "save:{tmp}/no/such/folder/r.rrd", ["folder", "does not exist"]),
    ("--rerun", "record", ["rerun mode 'record' is not one of"]),
    ("--boxes", "{tmp}/boxes.json", ["boxes file", "does not exist"]),
])
def test_unusable_outputs_and_options_are_one_line(rig, capsys, flag, value, phrases):
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", str(rig["frames"]),
                         "--intrinsics", str(rig["cam"]), *([] if flag == "--boxes" else ["--box", BOX_ARG]),
                         flag, value.format(tmp=rig["tmp"]), "-q")
    assert_one_line_error(rc, err, *phrases)


def test_killed_run_leaves_whole_json_lines(rig):
    """SIGKILL `poselectr run` mid-stream: the JSON lines written so far are whole records."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    frames = rig["tmp"] / "many"
    frames.mkdir()
    png = cv2.imencode(".png", np.full((480, 640, 3), 60, np.uint8))[1].tobytes()
    for i in range(200):
        (frames / f"{i:04d}.png").write_bytes(png)
    out = rig["tmp"] / "p.jsonl"
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen(
        [sys.executable, "-m", "poselectr.cli", "run", "--model", str(rig["model"]), "--source",
         str(frames), "--intrinsics", str(rig["cam"]), "--box", BOX_ARG, "--json-out", str(out),
         "-q"], cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(repo)})
    try:
        t0 = time.monotonic()
        # past two 8 KiB buffers' worth (a block-buffered file would end mid-line by now)
        while not (out.exists() and out.stat().st_size > 20_000):
            assert proc.poll() is None and time.monotonic() - t0 < 120
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    text = out.read_text()
    assert text.endswith("\n")
    records = [json.loads(line) for line in text.splitlines()]
    assert 10 < len(records) < 200
    assert [r["frame"] for r in records] == list(range(len(records)))


# --- sources ----------------------------------------------------------------------------------

def test_camera_that_does_not_exist(rig, capsys):
    t0 = time.monotonic()
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", "63",
                         "--intrinsics", str(rig["cam"]), "--box", BOX_ARG)
    assert_one_line_error(rc, err, "camera 63 could not be opened", "/dev/video63 does not exist")
    assert time.monotonic() - t0 < 10


def test_folder_without_images_and_folder_of_damaged_images(rig, capsys):
    junk = rig["tmp"] / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("no images here")
    (junk / "data.bin").write_bytes(b"\x00" * 100)
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", str(junk),
                         "--intrinsics", str(rig["cam"]), "--box", BOX_ARG)
    assert_one_line_error(rc, err, "holds no images (2 other files", "image suffixes:")
    broken = rig["tmp"] / "broken"
    broken.mkdir()
    (broken / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
    (broken / "b.jpg").write_bytes(b"")
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", str(broken),
                         "--intrinsics", str(rig["cam"]), "--box", BOX_ARG)
    assert_one_line_error(rc, err, "gave no frames (2 image(s) could not be decoded)",
                          "images or video that OpenCV can decode")


def test_damaged_and_unusual_image_files_in_a_folder(rig, capsys, helpers):
    """Truncated, empty, mislabelled files are skipped (frame indices keep their gaps); grey, RGBA
    and 16-bit files are converted, as the probe model's view of the crop shows."""
    meta = helpers.make_metadata(16, (1,), translation="absolute", crop_scale=1.0)
    probe = helpers.build_model(rig["tmp"] / "probe.onnx", np.r_[np.eye(3).ravel(), 0, 0, 0][None],
                                meta, kind="probe")
    V = 200  # bright enough that the probe's absolute-mode "depth" is in front of the camera
    d = rig["tmp"] / "mixed"
    d.mkdir()
    png = cv2.imencode(".png", np.full((48, 64, 3), V, np.uint8))[1].tobytes()
    jpg = cv2.imencode(".jpg", np.full((48, 64, 3), V, np.uint8))[1].tobytes()
    files = {
        "00_colour.png": png,
        "01_truncated.png": png[: len(png) // 2],
        "02_truncated.jpg": jpg[: len(jpg) // 2],
        "03_empty.png": b"",
        "04_text.jpg": b"this is not a jpeg",
        "05_grey.png": cv2.imencode(".png", np.full((48, 64), V, np.uint8))[1].tobytes(),
        "06_rgba.png": cv2.imencode(".png", np.dstack([np.full((48, 64, 3), V, np.uint8),
                                                       np.full((48, 64), 7, np.uint8)]))[1].tobytes(),
        "07_16bit.png": cv2.imencode(".png", np.full((48, 64, 3), V * 257, np.uint16))[1].tobytes(),
        "08_16bit_grey.tif": cv2.imencode(".tif", np.full((48, 64), V * 257, np.uint16))[1].tobytes(),
        "notes.txt": b"not an image",
    }
    for name, data in files.items():
        (d / name).write_bytes(data)
    (d / "sub.png").mkdir()  # a folder with an image name
    out = rig["tmp"] / "p.jsonl"
    rc, err, _ = run_cli(capsys, "--model", str(probe), "--source", str(d), "--box", "1,8,0,48,48",
                         "--json-out", str(out), "--no-undistort", "--intrinsics", str(rig["cam"]))
    assert rc == 0, err
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["path"].rsplit("/", 1)[1] for r in records] == [
        "00_colour.png", "05_grey.png", "06_rgba.png", "07_16bit.png", "08_16bit_grey.tif"]
    assert [r["frame"] for r in records] == [0, 5, 6, 7, 8]
    expected = (V / 255.0 - np.array(meta.mean)) / np.array(meta.std)
    for r in records:
        np.testing.assert_allclose(r["poses"][0]["t"], expected, atol=1e-5)


class _Capture:
    """A camera that gives `n` frames and then stalls in read() or drops out."""

    def __init__(self, n, then, release, start=0):
        self.n, self.then, self.i, self.release_event, self.start = n, then, 0, release, start

    def isOpened(self):
        return True

    def get(self, prop):
        return 30.0 if prop == cv2.CAP_PROP_FPS else -1.0

    def read(self):
        if self.i < self.n:
            self.i += 1
            time.sleep(0.01)
            return True, np.full((480, 640, 3), (self.start + self.i) % 256, np.uint8)
        if self.then == "stall":
            self.release_event.wait()
        return False, None

    def release(self):
        pass


@pytest.fixture
def release():
    event = threading.Event()
    yield event
    event.set()


@pytest.mark.parametrize("then", ["stall", "disconnect"])
def test_camera_that_stalls_or_disconnects_mid_stream(rig, capsys, monkeypatch, release, then):
    """The frames before the failure are processed and written whole; the run ends with exit 2,
    the measured summary and one error line."""
    monkeypatch.setattr("runtime.sources.open_source", lambda spec, **kw: CaptureSource(
        lambda: _Capture(4, then, release), "camera 7", live=True, read_timeout=0.3, reconnects=0))
    out = rig["tmp"] / "p.jsonl"
    t0 = time.monotonic()
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", "7", "--intrinsics",
                         str(rig["cam"]), "--box", BOX_ARG, "--json-out", str(out), "-q")
    assert time.monotonic() - t0 < 10
    errors = [line for line in err if line.startswith("error:")]
    problem = "stalled: no frame for 0.3 s" if then == "stall" else "disconnected"
    assert rc == 2 and len(errors) == 1 and f"camera 7 {problem} after frame" in errors[0], err
    assert "ending the stream" in errors[0]
    records = [json.loads(line) for line in out.read_text().splitlines()]  # whole lines only
    assert 1 <= len(records) <= 4 and all(r["poses"][0]["valid"] for r in records)
    assert any(f"{len(records)} frames" in line for line in err)  # the summary of what ran


def test_json_lines_reach_the_file_as_frames_are_done(rig, capsys, monkeypatch, release):
    """While a live source waits for its next frame, the poses of the frames done are already in
    the file, whole (a watchdog that kills the run, or `tail -f`, sees every finished frame)."""
    monkeypatch.setattr("runtime.sources.open_source", lambda spec, **kw: CaptureSource(
        lambda: _Capture(3, "stall", release), "camera 7", live=True, read_timeout=20.0,
        reconnects=0))
    out = rig["tmp"] / "p.jsonl"
    result = {}

    def run():
        try:
            result["rc"] = main(["run", "--model", str(rig["model"]), "--source", "7",
                                 "--intrinsics", str(rig["cam"]), "--box", BOX_ARG, "--json-out",
                                 str(out), "-q"])
        except BaseException as e:  # noqa: BLE001 - reported below
            result["error"] = e

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not (out.exists() and out.read_text().count("\n") == 3):
        assert thread.is_alive() and time.monotonic() - t0 < 15, result
        time.sleep(0.02)
    assert thread.is_alive()  # still waiting for frame 3
    assert [json.loads(line)["frame"] for line in out.read_text().splitlines()] == [0, 1, 2]
    release.set()  # the camera answers (with nothing): the run ends
    thread.join(timeout=30)
    assert result.get("rc") == 2, result


def test_camera_that_drops_out_and_comes_back(rig, capsys, monkeypatch, release):
    opened = []

    def opener():
        opened.append(1)
        return _Capture(3, "disconnect" if len(opened) < 3 else "stall", release, 100 * len(opened))

    monkeypatch.setattr("runtime.sources.open_source", lambda spec, **kw: CaptureSource(
        opener, "camera 7", live=True, read_timeout=0.5, reconnects=3))
    out = rig["tmp"] / "p.jsonl"
    rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", "7", "--intrinsics",
                         str(rig["cam"]), "--box", BOX_ARG, "--json-out", str(out), "-q",
                         "--max-frames", "5")
    assert rc == 0, err
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(records) == 5 and len(opened) >= 2
    indices = [r["frame"] for r in records]
    assert indices == sorted(set(indices))  # numbering continues across reconnects


def test_video_that_ends_and_video_cut_short(rig, capsys):
    video = rig["tmp"] / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    for i in range(8):
        writer.write(np.full((480, 640, 3), 20 * i, np.uint8))
    writer.release()
    data = video.read_bytes()
    cut = rig["tmp"] / "cut.avi"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    for path, frames in ((video, 8), (cut, None)):
        out = rig["tmp"] / f"{path.stem}.jsonl"
        rc, err, _ = run_cli(capsys, "--model", str(rig["model"]), "--source", str(path),
                             "--intrinsics", str(rig["cam"]), "--box", BOX_ARG, "--json-out", str(out))
        records = [json.loads(line) for line in out.read_text().splitlines()]
        if frames is not None:
            assert rc == 0 and len(records) == frames, err
        else:  # a cut file: the frames that are whole, then a clean end or one clear error
            assert rc == 0 or (rc == 2 and err[-1].startswith("error: ")), err
            assert 1 <= len(records) < 8
        assert [r["frame"] for r in records] == list(range(len(records)))


# --- frames in memory -------------------------------------------------------------------------

def test_huge_frames_work_with_bounded_memory(rig):
    """8000x6000 (48 MP) frames: uint8 with undistortion, and float32, whose conversion must not
    make frame-sized float temporaries (it took 2.3 GB extra for float64 before)."""
    dist = CameraIntrinsics(K=K * [[12.5], [12.5], [1]] + [[0, 0, 0], [0, 0, 0], [0, 0, 0]],
                            dist=[-0.05, 0.01, 0, 0, 0], width=640, height=480)
    pipe = PosePipeline(PoseSession(rig["model"]), dist.scaled_to(8000, 6000))
    big = np.full((6000, 8000, 3), 90, np.uint8)
    box = tuple(v * 12.5 for v in BOX)
    (pose,) = pipe.process(big, [(1, box)])
    assert pose.valid and pipe.last_image.shape == (6000, 8000, 3)
    del big
    frame = np.full((6000, 8000, 3), 0.5, np.float32)
    pre = PosePipeline(PoseSession(rig["model"]), CameraIntrinsics(K=K, width=640, height=480))
    tracemalloc.start()
    try:
        (pose,) = pre.process(frame, [(1, box)])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert pose.valid
    # the uint8 result (1/4 of the input) plus bounded bands, not float copies of the frame
    assert peak < 0.4 * frame.nbytes, f"{peak / 1e6:.0f} MB for a {frame.nbytes / 1e6:.0f} MB frame"


def test_frame_too_wide_to_undistort_is_refused_clearly(rig):
    wide = CameraIntrinsics(K=[[20000, 0, 19999.5], [0, 20000, 1.5], [0, 0, 1]], dist=[0.1, 0, 0, 0, 0],
                            width=40000, height=4)
    pipe = PosePipeline(PoseSession(rig["model"]), wide)
    with pytest.raises(FrameError, match="40000x4: OpenCV cannot undistort .* --no-undistort"):
        pipe.process(np.zeros((4, 40000, 3), np.uint8), [(1, (100, 0, 50, 4))])
    pipe = PosePipeline(PoseSession(rig["model"]), wide, undistort=False)
    (pose,) = pipe.process(np.zeros((4, 40000, 3), np.uint8), [(1, (100, 0, 50, 4))])
    assert pose.valid


def test_pipeline_fuzz(rig):
    """Any detections (unknown ids, wild boxes, whole-frame mixes) on any small frame: a list
    of poses, one per detection, or a PoselectrError."""
    meta = rig["helpers"].make_metadata(16, (1, 4), translation="site")
    table = np.stack([rig["code"], np.r_[np.full(9, np.nan), 0, 0, 1]])  # object 4 answers NaN
    pipe = PosePipeline(PoseSession(rig["helpers"].build_model(rig["tmp"] / "two.onnx", table, meta)),
                        CameraIntrinsics(K=K, width=640, height=480))
    number = st.one_of(st.floats(-100, 700), st.floats(allow_nan=True, allow_infinity=True))
    det = st.tuples(st.sampled_from([1, 4, 4, 2, -1]),
                    st.one_of(st.none(), st.tuples(number, number, number, number)))

    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
    @example(dets=[(1, (0.0, 0.0, 1.0, 1.0)), (1, (0.0, 0.0, 1.0, 1.7e308))], size=(480, 640))
    @given(dets=st.one_of(st.none(), st.lists(det, max_size=4)),
           size=st.sampled_from([(480, 640), (240, 320), (120, 160), (480, 480)]))
    def check(dets, size):
        image = np.zeros((*size, 3), np.uint8)
        try:
            poses = pipe.process(image, dets)
        except PoselectrError as e:
            assert "\n" not in str(e)
            return
        assert len(poses) == (1 if dets is None else len(dets))
        for p, d in zip(poses, dets or []):
            assert p.obj_id == d[0]
            assert p.valid == (d[0] == 1), p.reason  # object 4's NaN output is flagged
            if p.valid:
                assert abs(np.linalg.det(p.R) - 1) < 1e-5 and p.t[2] > 0

    check()
