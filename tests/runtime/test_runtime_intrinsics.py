"""CameraIntrinsics: validation, resolution scaling, OpenCV/ROS/BOP load and save."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.intrinsics import CameraIntrinsics, IntrinsicsError, load_bop, load_opencv, save_opencv
from runtime.ros_camera import load_ros_yaml, save_ros_yaml

K = np.array([[612.345678901, 0.0, 321.5], [0.0, 610.25, 238.75], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.083, 0.0011, -0.0007, -0.012])


@pytest.fixture
def cam():
    return CameraIntrinsics(K=K, dist=DIST, width=640, height=480)


def test_validation():
    with pytest.raises(IntrinsicsError, match="3x3"):
        CameraIntrinsics(K=np.eye(2), width=10, height=10)
    with pytest.raises(IntrinsicsError, match="focal lengths must be positive"):
        CameraIntrinsics(K=np.diag([0.0, 1.0, 1.0]), width=10, height=10)
    with pytest.raises(IntrinsicsError, match="form"):
        CameraIntrinsics(K=np.ones((3, 3)), width=10, height=10)
    with pytest.raises(IntrinsicsError, match="3 distortion coefficients"):
        CameraIntrinsics(K=K, dist=[0.1, 0.2, 0.3], width=640, height=480)
    with pytest.raises(IntrinsicsError, match="NaN"):
        CameraIntrinsics(K=K, dist=[np.nan, 0, 0, 0], width=640, height=480)
    with pytest.raises(IntrinsicsError, match="positive"):
        CameraIntrinsics(K=K, width=0, height=480)


def test_arrays_are_copied_and_read_only(cam):
    k = K.copy()
    c = CameraIntrinsics(K=k, width=640, height=480)
    k[0, 0] = 1.0
    assert c.K[0, 0] == K[0, 0]
    with pytest.raises(ValueError):
        c.K[0, 0] = 2.0


def test_scaled_to_matches_resampled_pixels(cam):
    half = cam.scaled_to(320, 240)
    assert half.size == (320, 240)
    np.testing.assert_array_equal(half.dist, cam.dist)
    # a point's projection moves exactly as the pixel grid does: x -> (x + 0.5) * s - 0.5
    X = np.array([0.03, -0.02, 0.7])
    uv = (K @ X)[:2] / X[2]
    uv_half = (half.K @ X)[:2] / X[2]
    np.testing.assert_allclose(uv_half, (uv + 0.5) * 0.5 - 0.5, rtol=0, atol=1e-9)
    assert cam.scaled_to(640, 480) is cam
    # rounding of 16:9 modes is within a pixel: accepted
    wide = CameraIntrinsics(K=K, width=1280, height=720)
    assert wide.scaled_to(854, 480).size == (854, 480)


def test_scaled_to_refuses_other_aspect(cam):
    with pytest.raises(IntrinsicsError, match="aspect ratio"):
        cam.scaled_to(640, 360)


def test_opencv_round_trip(tmp_path, cam):
    for suffix in (".yaml", ".xml", ".json"):
        path = tmp_path / f"cam{suffix}"
        save_opencv(cam, path)
        back = load_opencv(path)
        assert back.size == cam.size
        np.testing.assert_allclose(back.K, cam.K, rtol=1e-14)
        np.testing.assert_allclose(back.dist, cam.dist, rtol=1e-14)
        assert CameraIntrinsics.load(path) == back


def test_opencv_file_written_by_opencv_itself(tmp_path):
    # what OpenCV's calibration sample writes (a column distortion vector, extra keys)
    path = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "today")
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", DIST.reshape(-1, 1))
    fs.write("avg_reprojection_error", 0.21)
    fs.release()
    c = CameraIntrinsics.load(path)
    assert c.size == (1280, 720)
    np.testing.assert_allclose(c.dist, DIST)


def test_opencv_missing_keys(tmp_path):
    path = tmp_path / "partial.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K)
    fs.release()
    with pytest.raises(IntrinsicsError, match="image_width"):
        load_opencv(path)


def test_ros_round_trip(tmp_path, cam):
    path = tmp_path / "ost.yaml"
    save_ros_yaml(cam, path, camera_name="narrow_stereo")
    back = load_ros_yaml(path)
    assert back == cam
    assert CameraIntrinsics.load(path) == cam
    eight = CameraIntrinsics(K=K, dist=np.arange(8) * 0.01, width=640, height=480)
    save_ros_yaml(eight, path)
    assert "rational_polynomial" in path.read_text()
    assert load_ros_yaml(path) == eight


ROS_TEXT = """# written by camera_calibration
image_width: 640
image_height: 480
camera_name: "head_camera"
camera_matrix:
  rows: 3
  cols: 3
  data: [612.345678901, 0, 321.5,
         0, 610.25, 238.75,
         0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data:
    - -0.21
    - 0.083
    - 0.0011
    - -0.0007
    - -0.012
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [612.3, 0, 321.5, 0, 0, 610.25, 238.75, 0, 0, 0, 1, 0]  # K | 0
"""


def test_ros_hand_written_layout(tmp_path, cam):
    path = tmp_path / "head_camera.yaml"
    path.write_text(ROS_TEXT)
    assert CameraIntrinsics.load(path) == cam


def test_ros_refuses_fisheye_and_garbage(tmp_path):
    path = tmp_path / "fish.yaml"
    path.write_text(ROS_TEXT.replace("plumb_bob", "equidistant"))
    with pytest.raises(IntrinsicsError, match="equidistant"):
        load_ros_yaml(path)
    path.write_text("image_width: 640\n  oops: [1, 2\n")
    with pytest.raises(IntrinsicsError, match=r"fish.yaml:2"):
        load_ros_yaml(path)
    path.write_text("image_width: 640\nimage_height: 480\n")
    with pytest.raises(IntrinsicsError, match="missing 'camera_matrix'"):
        load_ros_yaml(path)


@pytest.mark.parametrize(
    "text, match",
    [
        ("image_width: 640\nimage_height: 480\ncamera_matrix:\n\trows: 3\n",
         r"fish.yaml:4: .*Tabs"),
        ("image_width: 640\ncamera_matrix:\n  rows: 3\n  data: [1, 2,\n    3\nw: 1\n",
         r"fish.yaml:4: unterminated list for 'data'"),
        ("- 640\n- 480\n", "top level is not a mapping"),
        ("just some words\n", r"fish.yaml:1: "),
        (ROS_TEXT.replace("  cols: 3\n  data: [612", "  cols: 3\n  dat: [612"), "missing 'data'"),
        (ROS_TEXT.replace("  data: [612.345678901", "  data: [fx"), "malformed camera_matrix"),
        (ROS_TEXT.replace("    - 0.083\n", "    - k2\n"), "malformed distortion_coefficients"),
        (ROS_TEXT.replace("image_width: 640", "image_width: wide"),
         "image_width/image_height must be numbers"),
    ],
)
def test_ros_errors_are_one_line_and_say_what_to_fix(tmp_path, text, match):
    path = tmp_path / "fish.yaml"
    path.write_text(text)
    with pytest.raises(IntrinsicsError, match=match) as info:
        load_ros_yaml(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


OST = Path(__file__).with_name("camera_calibration_ost.yaml")


def test_ros_file_as_camera_calibration_writes_it(tmp_path):
    c = CameraIntrinsics.load(OST)  # no %YAML directive: detected as ROS, read by cv2.FileStorage
    assert c.size == (640, 480)
    np.testing.assert_array_equal(c.K, [[612.345679, 0, 321.5], [0, 610.25, 238.75], [0, 0, 1]])
    np.testing.assert_array_equal(c.dist, DIST)
    text = OST.read_text()
    # rational_polynomial: camera_calibration writes its 8 coefficients under "cols: 5"
    eight = tmp_path / "rational.yaml"
    eight.write_text(text.replace("plumb_bob", "rational_polynomial").replace(
        "-0.012000]", "-0.012000, 0.100000, 0.020000, 0.003000]"))
    np.testing.assert_array_equal(load_ros_yaml(eight).dist, [*DIST, 0.1, 0.02, 0.003])
    # Windows line ends, a %YAML directive, and a camera1394 GUID name (digits first, unquoted)
    for variant in (text.replace("\n", "\r\n"), "%YAML:1.0\n" + text,
                    text.replace("narrow_stereo", "00b09d0100990bb2  # the camera's GUID")):
        path = tmp_path / "variant.yaml"
        path.write_bytes(variant.encode())
        assert load_ros_yaml(path) == c


def test_ros_yaml_written_by_pyyaml(tmp_path, cam):
    # yaml.safe_dump's block style: sorted keys, lists at their key's own indentation
    lines = ["camera_matrix:", "  cols: 3", "  data:", *(f"  - {v!r}" for v in K.ravel().tolist()),
             "  rows: 3", "camera_name: head_camera", "distortion_coefficients:", "  cols: 5", "  data:",
             *(f"  - {v!r}" for v in DIST.tolist()), "  rows: 1", "distortion_model: plumb_bob",
             "image_height: 480", "image_width: 640"]
    path = tmp_path / "pyyaml.yaml"
    path.write_text("\n".join(lines) + "\n")
    assert load_ros_yaml(path) == cam


def test_bop_scene_camera(tmp_path):
    path = tmp_path / "scene_camera.json"
    entry = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}
    other = {"cam_K": (K * [[2], [2], [1]]).reshape(-1).tolist(), "depth_scale": 0.1}
    path.write_text(json.dumps({"0": entry, "1": entry}))
    c = CameraIntrinsics.load(path, image_size=(640, 480))
    np.testing.assert_array_equal(c.K, K)
    assert not c.has_distortion and c.size == (640, 480)
    with pytest.raises(IntrinsicsError, match="does not record the image size"):
        load_bop(path)
    path.write_text(json.dumps({"0": entry, "1": other}))
    with pytest.raises(IntrinsicsError, match="2 different camera matrices.*pass the dataset's camera.json"):
        load_bop(path, image_size=(640, 480))
    np.testing.assert_array_equal(load_bop(path, image_id=1, image_size=(640, 480)).K[0, 0], 2 * K[0, 0])
    with pytest.raises(IntrinsicsError, match="no entry for image 7"):
        load_bop(path, image_id=7, image_size=(640, 480))


def test_bop_camera_json(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"cx": 325.26, "cy": 242.05, "fx": 572.41, "fy": 573.57,
                                "depth_scale": 1.0, "width": 640, "height": 480}))
    c = CameraIntrinsics.load(path)
    assert c.size == (640, 480) and c.K[0, 0] == 572.41 and c.K[1, 2] == 242.05


def test_load_errors(tmp_path):
    with pytest.raises(IntrinsicsError, match="does not exist"):
        CameraIntrinsics.load(tmp_path / "none.yaml")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(IntrinsicsError, match="not valid JSON"):
        CameraIntrinsics.load(bad)
    binary = tmp_path / "cam.yaml"
    binary.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(IntrinsicsError, match="not a text file"):
        CameraIntrinsics.load(binary)


def test_bop_camera_json_with_a_word_for_a_number_names_the_fields(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({"fx": "a", "fy": 500, "cx": 320, "cy": 240, "width": 640, "height": 480}))
    with pytest.raises(IntrinsicsError, match="fx, fy, cx and cy .* must be numbers"):
        load_bop(path)
