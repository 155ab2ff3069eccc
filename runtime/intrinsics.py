"""Camera intrinsics: the camera matrix, lens distortion and the image size they belong to.

Three file formats are read, and the first two written:

* OpenCV YAML/XML/JSON as `cv2.FileStorage` writes it (``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``), e.g. OpenCV's calibration
  sample and `poselectr calibrate`.
* ROS ``camera_info`` YAML (``camera_calibration``'s ``ost.yaml``). PyYAML is not a dependency
  of the device install; OpenCV's own YAML reader (`cv2.FileStorage`) parses it.
* BOP ``scene_camera.json`` (one entry per image: ``cam_K``) and BOP's dataset-level
  ``camera.json`` (``fx, fy, cx, cy, width, height``). BOP images are already undistorted.

Distortion coefficients follow OpenCV's order ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3,
s4[, tx, ty]]]])``; they act on normalized image coordinates and so do not change with the image
resolution, while K does.
"""

from __future__ import annotations

import json
import numbers
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime.errors import PoselectrError, first_line

# Lengths cv2.initUndistortRectifyMap accepts (0 means no distortion).
DIST_LENGTHS = (0, 4, 5, 8, 12, 14)


class IntrinsicsError(PoselectrError, ValueError):
    """A camera intrinsics file or value is missing, malformed or does not fit the frames."""


class ImageSizeUnknownError(IntrinsicsError):
    """The file does not record the image size K belongs to, and none was passed."""


@dataclass(frozen=True, eq=False)
class CameraIntrinsics:
    """A pinhole camera with OpenCV lens distortion.

    Attributes:
        K: (3, 3) camera matrix [px], ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
        dist: (N,) distortion coefficients, N in `DIST_LENGTHS`, OpenCV order; unitless.
        width: image width [px] that K belongs to.
        height: image height [px] that K belongs to.
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    width: int = 0
    height: int = 0

    def __post_init__(self) -> None:
        try:
            K = np.array(self.K, dtype=np.float64)
            dist = np.array(self.dist, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            raise IntrinsicsError(f"camera matrix or distortion is not numeric: {e}") from None
        if K.shape != (3, 3):
            raise IntrinsicsError(f"camera matrix must be 3x3, got shape {K.shape}")
        if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
            raise IntrinsicsError("camera matrix or distortion contains NaN or inf")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise IntrinsicsError(f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise IntrinsicsError(
                f"camera matrix must have the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
            )
        if dist.size not in DIST_LENGTHS:
            raise IntrinsicsError(
                f"{dist.size} distortion coefficients; OpenCV takes {DIST_LENGTHS[1:]} "
                "(k1, k2, p1, p2[, k3, ...])"
            )
        for name, v in (("width", self.width), ("height", self.height)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not np.isfinite(v):
                raise IntrinsicsError(f"image {name} must be a number of pixels, got {v!r}")
        if int(self.width) != self.width or int(self.height) != self.height:
            raise IntrinsicsError(f"image size must be whole pixels, got {self.width}x{self.height}")
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise IntrinsicsError(f"image size must be positive, got {self.width}x{self.height}")
        K.setflags(write=False)
        dist.setflags(write=False)
        # frozen dataclass: the validated, read-only copies replace the caller's arrays
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) [px]."""
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is non-zero (undistortion would change pixels)."""
        return bool(np.any(self.dist != 0))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraIntrinsics):
            return NotImplemented
        return (
            self.size == other.size
            and np.array_equal(self.K, other.K)
            and np.array_equal(_pad_dist(self.dist), _pad_dist(other.dist))
        )

    def __repr__(self) -> str:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        return (
            f"CameraIntrinsics({self.width}x{self.height}, fx={fx:.2f}, fy={fy:.2f}, "
            f"cx={cx:.2f}, cy={cy:.2f}, dist={np.round(self.dist, 6).tolist()})"
        )

    def scaled_to(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera at another resolution of the same field of view.

        Cameras offer several resolutions of one sensor readout; K scales with them while the
        distortion coefficients (normalized coordinates) do not. A different aspect ratio means a
        cropped sensor mode, whose principal point cannot be inferred, so it is refused.

        Args:
            width: target image width [px].
            height: target image height [px].

        Returns:
            Intrinsics for `width` x `height`.

        Raises:
            IntrinsicsError: the aspect ratio differs by more than one pixel's rounding.
        """
        if (width, height) == self.size:
            return self
        if width <= 0 or height <= 0:
            raise IntrinsicsError(f"image size must be positive, got {width}x{height}")
        sx, sy = width / self.width, height / self.height
        # Resolutions are rounded to whole (often even) pixels, e.g. 1280x720 -> 854x480, so allow
        # the two scales to disagree by about one pixel of the larger side.
        if abs(sx - sy) * max(width, height) > 1.0 + 1e-9:
            raise IntrinsicsError(
                f"intrinsics are for {self.width}x{self.height} but the frames are {width}x{height}: "
                "a different aspect ratio is a different (cropped) sensor mode; calibrate the "
                "camera at this resolution"
            )
        K = self.K.copy()
        # OpenCV puts pixel centres at integer coordinates, so x -> (x + 0.5) * s - 0.5.
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraIntrinsics(K=K, dist=self.dist, width=width, height=height)

    @staticmethod
    def load(
        path: str | Path, *, image_id: int | None = None, image_size: tuple[int, int] | None = None
    ) -> CameraIntrinsics:
        """Read intrinsics from an OpenCV, ROS camera_info or BOP file (detected from content).

        Args:
            path: the file.
            image_id: for BOP ``scene_camera.json``, which image's entry (default: the only
                camera in the file, or an error when entries differ).
            image_size: (width, height) [px] to use when the file does not record the image
                size (BOP ``scene_camera.json`` does not).
        """
        path = Path(path)
        text = _read_text(path)
        if path.suffix.lower() == ".json":
            try:
                doc = json.loads(text)
            except json.JSONDecodeError as e:
                raise IntrinsicsError(f"{path}: not valid JSON: {e}") from None
            if isinstance(doc, dict) and "camera_matrix" in doc:
                return load_opencv(path)
            return load_bop(path, image_id=image_id, image_size=image_size)
        stripped = text.lstrip()
        if stripped.startswith("%YAML") or stripped.startswith("<?xml") or "!!opencv-matrix" in text:
            return load_opencv(path)
        from runtime.ros_camera import load_ros_yaml

        return load_ros_yaml(path)


def _pad_dist(d: np.ndarray) -> np.ndarray:
    out = np.zeros(14)
    out[: d.size] = d
    return out


def _read_text(path: Path) -> str:
    if not path.exists():
        raise IntrinsicsError(f"camera intrinsics file {path} does not exist")
    if not path.is_file():
        raise IntrinsicsError(f"camera intrinsics path {path} is not a file")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise IntrinsicsError(f"{path} is not a text file (OpenCV/ROS YAML or BOP JSON)") from None


# --- OpenCV FileStorage -------------------------------------------------------------------------


def load_opencv(path: str | Path) -> CameraIntrinsics:
    """Read an OpenCV FileStorage file (YAML, XML or JSON) with ``camera_matrix``,
    ``distortion_coefficients`` (optional), ``image_width`` and ``image_height``."""
    import cv2

    path = Path(path)
    _read_text(path)
    layout = ("an OpenCV calibration file is YAML/XML/JSON with camera_matrix, image_width and "
              "image_height, as `poselectr calibrate` writes it")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = fs.isOpened()
    except (cv2.error, SystemError) as e:
        raise IntrinsicsError(f"{path}: OpenCV cannot parse it ({_cv_detail(e)}); {layout}") from None
    if not opened:
        raise IntrinsicsError(f"{path}: OpenCV cannot open it as a FileStorage file; {layout}")
    try:
        try:
            K = fs.getNode("camera_matrix").mat()
        except cv2.error as e:  # e.g. a top level that is not a mapping
            raise IntrinsicsError(f"{path}: unexpected layout ({_cv_detail(e)}); {layout}") from None
        if K is None:
            raise IntrinsicsError(f"{path}: no 'camera_matrix' matrix")
        d_node = fs.getNode("distortion_coefficients")
        dist = np.zeros(0) if d_node.empty() else d_node.mat()
        if dist is None:
            raise IntrinsicsError(f"{path}: 'distortion_coefficients' is not a matrix")
        size = []
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if node.empty() or not node.isInt() and not node.isReal():
                raise IntrinsicsError(f"{path}: missing '{key}' (the image size K belongs to)")
            size.append(node.real())
    finally:
        fs.release()
    try:
        return CameraIntrinsics(K=K, dist=dist, width=size[0], height=size[1])
    except IntrinsicsError as e:
        raise IntrinsicsError(f"{path}: {e}") from None


def _cv_detail(e: Exception) -> str:
    """OpenCV's message without its source-file prefix (the binding wraps some in SystemError)."""
    if isinstance(e, SystemError) and (e.__cause__ or e.__context__):
        e = e.__cause__ or e.__context__
    text = first_line(e)
    m = re.search(r"error: \(-?\d+:[^)]*\) (.*)", text)
    return m.group(1).strip() if m else text


def save_opencv(intrinsics: CameraIntrinsics, path: str | Path) -> None:
    """Write intrinsics as OpenCV FileStorage (format from the suffix: .yaml/.yml, .xml, .json)."""
    import cv2

    from runtime.model_file import atomic_write_bytes

    path = Path(path)
    # FileStorage picks the format from the name and only writes to a name; it writes into a
    # private temporary folder, whose file then replaces `path` in one atomic write
    with tempfile.TemporaryDirectory(prefix=".intrinsics.") as tmp:
        scratch = Path(tmp) / f"intrinsics{path.suffix}"
        fs = cv2.FileStorage(str(scratch), cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise IntrinsicsError(f"cannot write {path}: OpenCV writes .yaml, .yml, .xml or .json")
        try:
            fs.write("image_width", int(intrinsics.width))
            fs.write("image_height", int(intrinsics.height))
            fs.write("camera_matrix", np.asarray(intrinsics.K, dtype=np.float64))
            # OpenCV's own calibration writes the distortion as a row vector; keep that shape.
            dist = intrinsics.dist if intrinsics.dist.size else np.zeros(5)
            fs.write("distortion_coefficients", dist.reshape(1, -1))
        finally:
            fs.release()
        data = scratch.read_bytes()
    try:
        atomic_write_bytes(path, lambda f: f.write(data))
    except OSError as e:
        raise IntrinsicsError(f"cannot write {path} ({e.strerror})") from None


# --- ROS camera_info YAML -----------------------------------------------------------------------

def load_bop(
    path: str | Path, *, image_id: int | None = None, image_size: tuple[int, int] | None = None
) -> CameraIntrinsics:
    """Read a BOP ``scene_camera.json`` entry or a BOP dataset ``camera.json``.

    Args:
        path: the JSON file.
        image_id: which ``scene_camera.json`` entry; default: the only camera matrix the file
            uses (an error if its entries differ).
        image_size: (width, height) [px]; required for ``scene_camera.json``, which does not
            record it (BOP's ``camera.json`` does).
    """
    path = Path(path)
    try:
        doc = json.loads(_read_text(path))
    except json.JSONDecodeError as e:
        raise IntrinsicsError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(doc, dict):
        raise IntrinsicsError(f"{path}: expected a JSON object")
    if {"fx", "fy", "cx", "cy"} <= doc.keys():
        K = [[doc["fx"], 0, doc["cx"]], [0, doc["fy"], doc["cy"]], [0, 0, 1]]
        w, h = doc.get("width"), doc.get("height")
        if w is None or h is None:
            if image_size is None:
                raise ImageSizeUnknownError(f"{path}: no width/height; pass the image size")
            w, h = image_size
        return _bop_intrinsics(path, K, w, h)
    entries = {k: v for k, v in doc.items() if isinstance(v, dict) and "cam_K" in v}
    if not entries:
        raise IntrinsicsError(
            f"{path}: neither a BOP scene_camera.json (entries with cam_K) nor a BOP camera.json "
            "(fx, fy, cx, cy)"
        )
    if image_id is not None:
        if str(image_id) not in entries:
            raise IntrinsicsError(f"{path}: no entry for image {image_id}")
        entry = entries[str(image_id)]
    else:
        try:
            Ks = {tuple(np.asarray(v["cam_K"], dtype=np.float64).reshape(-1)) for v in entries.values()}
        except (TypeError, ValueError) as e:
            raise IntrinsicsError(f"{path}: cam_K must be 9 numbers: {e}") from None
        if len(Ks) > 1:
            raise IntrinsicsError(
                f"{path}: its {len(entries)} images use {len(Ks)} different camera matrices, so "
                "no one of them is the camera's; pass the dataset's camera.json, a scene_camera.json "
                "whose images share one cam_K, or (from Python) load_bop(path, image_id=N)"
            )
        entry = next(iter(entries.values()))
    if image_size is None:
        raise ImageSizeUnknownError(
            f"{path}: scene_camera.json does not record the image size; pass it (BOP's camera.json "
            "lists width and height)"
        )
    try:
        K = np.array(entry["cam_K"], dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError) as e:
        raise IntrinsicsError(f"{path}: cam_K must be 9 numbers: {e}") from None
    return _bop_intrinsics(path, K, *image_size)


def _bop_intrinsics(path: Path, K, w, h) -> CameraIntrinsics:
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise IntrinsicsError(f"{path}: fx, fy, cx and cy (or cam_K) must be numbers, got "
                              f"{K}") from None
    try:
        return CameraIntrinsics(K=K, width=w, height=h)
    except (TypeError, ValueError) as e:
        raise IntrinsicsError(f"{path}: {e}") from None
