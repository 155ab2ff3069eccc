"""ROS camera_info YAML (what `camera_calibration` writes): read through `cv2.FileStorage`,
written in ROS's own layout. Intrinsics in pixels, as `runtime.intrinsics.CameraIntrinsics`.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from runtime.intrinsics import CameraIntrinsics, IntrinsicsError, _cv_detail, _read_text
from runtime.output_paths import write_text_atomic

_ROS_MODELS = {"plumb_bob": (5,), "rational_polynomial": (8,)}
_ROS_LAYOUT = ("a ROS camera_info file is `key: value` lines with camera_matrix and "
               "distortion_coefficients as indented rows, cols and data, as camera_calibration's "
               "ost.yaml")


def load_ros_yaml(path: str | Path) -> CameraIntrinsics:
    """Read a ROS ``camera_info`` YAML file (``camera_calibration``'s output).

    Supports the ``plumb_bob`` and ``rational_polynomial`` distortion models (OpenCV's own);
    ``equidistant`` (fisheye) is a different lens model and is refused.
    """
    path = Path(path)
    doc = _read_yaml(_read_text(path), path)
    doc = {} if doc is None else doc  # an empty file
    if not isinstance(doc, dict):
        raise IntrinsicsError(f"{path}: the top level is not a mapping of keys; {_ROS_LAYOUT}")
    try:
        width, height = doc["image_width"], doc["image_height"]
        cm = doc["camera_matrix"]
        K = np.array(cm["data"], dtype=np.float64).reshape(int(cm["rows"]), int(cm["cols"]))
    except KeyError as e:
        raise IntrinsicsError(f"{path}: ROS camera_info is missing {e}") from None
    except (TypeError, ValueError) as e:
        raise IntrinsicsError(f"{path}: malformed camera_matrix: {e}") from None
    model = doc.get("distortion_model", "plumb_bob")
    dist_doc = doc.get("distortion_coefficients", {"data": []})
    try:
        dist = np.array(dist_doc["data"], dtype=np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError) as e:
        raise IntrinsicsError(f"{path}: malformed distortion_coefficients: {e}") from None
    if model not in _ROS_MODELS:
        raise IntrinsicsError(
            f"{path}: distortion model {model!r} is not supported (only plumb_bob and "
            "rational_polynomial, which are OpenCV's model; fisheye/equidistant lenses need "
            "cv2.fisheye)"
        )
    if not isinstance(width, (int, float)) or not isinstance(height, (int, float)):
        raise IntrinsicsError(f"{path}: image_width/image_height must be numbers")
    try:
        return CameraIntrinsics(K=K, dist=dist, width=width, height=height)
    except IntrinsicsError as e:
        raise IntrinsicsError(f"{path}: {e}") from None


def save_ros_yaml(intrinsics: CameraIntrinsics, path: str | Path, camera_name: str = "camera") -> None:
    """Write intrinsics as a ROS ``camera_info`` YAML file (plumb_bob or rational_polynomial).

    The rectification matrix is the identity and the projection matrix is ``[K | 0]``, as for a
    monocular camera.
    """
    d = intrinsics.dist
    if d.size <= 5:
        model, n = "plumb_bob", 5
    elif d.size <= 8:
        model, n = "rational_polynomial", 8
    else:
        raise IntrinsicsError(
            f"ROS camera_info holds at most 8 distortion coefficients, these intrinsics have {d.size}"
        )
    dist = np.zeros(n)
    dist[: d.size] = d
    check_camera_name(camera_name)
    P = np.hstack([intrinsics.K, np.zeros((3, 1))])

    def mat(name: str, m: np.ndarray) -> str:
        rows, cols = (1, m.size) if m.ndim == 1 else m.shape
        data = ", ".join(repr(float(v)) for v in m.reshape(-1))
        return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"

    text = (
        f"image_width: {intrinsics.width}\n"
        f"image_height: {intrinsics.height}\n"
        f"camera_name: {camera_name}\n"
        + mat("camera_matrix", intrinsics.K)
        + f"distortion_model: {model}\n"
        + mat("distortion_coefficients", dist)
        + mat("rectification_matrix", np.eye(3))
        + mat("projection_matrix", P)
    )
    write_text_atomic(path, text)


def check_camera_name(camera_name: str) -> None:
    """Raise IntrinsicsError unless `camera_name` is a ROS camera_info name (letters, digits,
    _ . / -), so a caller can refuse it before the work whose result it names."""
    if not re.fullmatch(r"[A-Za-z0-9_./-]+", camera_name):
        raise IntrinsicsError(f"camera name {camera_name!r} must be letters, digits, _ . / -")


def _read_yaml(text: str, path: Path):
    """Parse camera_info YAML with `cv2.FileStorage` into dicts, lists, ints, floats and strings.

    FileStorage reads ROS's block and flow styles and ``#`` comment lines. What it does not take
    is rewritten first, line numbers kept: OpenCV 4 detects YAML in memory only by a leading
    ``%YAML`` directive (added when missing); a comment after an unquoted string would be read
    as part of the string (``distortion_model: plumb_bob  # k1..k3``: cut); an unquoted value
    that starts with a digit but is no number is a parse error (camera1394 names cameras by
    GUID, ``camera_name: 00b09d0100990bb2``: quoted); and a block list at its key's own
    indentation (PyYAML's style) is an indentation error (indented by two).
    """
    import cv2

    text = text.lstrip("\ufeff")
    header = 0 if text.lstrip().startswith("%YAML") else 1
    text = re.sub(r"(?m)^([ \t]*[\w.-]+:[ \t]+[^'\"\[{#\s][^\n]*?)[ \t]+#.*$", r"\1", text)
    text = re.sub(r"(?m)^(camera_name:[ \t]+)(\d[\w./-]*)(?=[ \t\r]|$)", r'\1"\2"', text)
    text = re.sub(r"(?m)^([ \t]*-(?:[ \t]|$))", r"  \1", text)
    try:
        fs = cv2.FileStorage("%YAML:1.0\n" * header + text,
                             cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as e:
        open_list = _unclosed_list(text)
        if open_list is not None:  # OpenCV reports it as bad indentation lines later
            raise IntrinsicsError(
                f"{path}:{open_list[0]}: unterminated list for {open_list[1]!r}: close it with ']'"
            ) from None
        detail = _cv_detail(e)
        m = re.search(r"\((\d+)\): (.+?)(?:'|\s+in function '[^']*')?$", detail)
        if m is None:
            raise IntrinsicsError(
                f"{path}: OpenCV cannot parse it as YAML ({detail}); {_ROS_LAYOUT}") from None
        line = max(1, int(m.group(1)) - header)
        raise IntrinsicsError(
            f"{path}:{line}: not camera_info YAML ({m.group(2).rstrip('.!')}); {_ROS_LAYOUT}"
        ) from None
    try:
        return _node_value(fs.root())
    finally:
        fs.release()


def _unclosed_list(text: str) -> tuple[int, str] | None:
    """(line, key) of a flow list or mapping that is never closed, if any."""
    depth, opened = 0, None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = re.sub(r"(^|\s)#.*", "", line)
        for ch in line:
            if ch in "[{":
                if depth == 0:
                    key = re.match(r"\s*([^:\s]+)\s*:", line)
                    opened = (lineno, key.group(1) if key else line.strip())
                depth += 1
            elif ch in "]}":
                depth = max(0, depth - 1)
    return opened if depth > 0 else None


def _node_value(node):
    """A FileStorage node as plain Python (None for an empty value)."""
    if node.isMap():
        return {k: _node_value(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None
