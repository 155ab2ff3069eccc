"""Frames to network inputs: checks, undistortion, square crops, colour order, normalization.

Accepted frames (anything else is refused with `FrameError`):

* shape (H, W) or (H, W, 1) grey, converted to BGR; (H, W, 3) BGR; (H, W, 4) BGRA, alpha dropped;
* dtype uint8; uint16 taken as full-range 16-bit (as PNG/TIFF store it) and scaled by
  255/65535 (logged once: 10/12-bit sensors in 16-bit containers will look dark); float32/64
  only when every value is finite and in [0, 1], scaled by 255. Other dtypes are refused rather
  than guessed at, since a wrong scale gives plausible-looking but wrong poses.

Boxes are (x, y, w, h) [px] in the (undistorted) frame; each becomes the square crop
``geometry.square_box(x, y, w, h, crop_scale)`` that training used. Undistortion keeps K as the
new camera matrix, so the same K decodes poses and box coordinates barely move for mild lenses.
Only the crops are undistorted (`Undistorter.crop`); the whole frame only when something shows
it. Crop pixels outside the (undistorted) frame are black.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np

from runtime.errors import PoselectrError
from runtime.geometry import crop_matrix, square_box
from runtime.intrinsics import CameraIntrinsics
from runtime.metadata import ModelMetadata
from runtime.test_time_crops import crop_angles, shifted_squares

log = logging.getLogger(__name__)

Box = tuple[float, float, float, float]  # (x, y, w, h) [px], top-left corner and size


class FrameError(PoselectrError, ValueError):
    """A frame or crop box that cannot be turned into a network input."""


def to_bgr_uint8(image: np.ndarray) -> np.ndarray:
    """Check a frame and convert it to (H, W, 3) uint8 BGR (see the module docstring's rules).

    Args:
        image: (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) frame.

    Returns:
        (H, W, 3) uint8 BGR; the input itself when it already is one.

    Raises:
        FrameError: not an array, empty, wrong shape, channel count or dtype, NaN/inf, or
            float values outside [0, 1].
    """
    if not isinstance(image, np.ndarray):
        raise FrameError(f"frame must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise FrameError(f"frame is empty (shape {image.shape})")
    if image.ndim not in (2, 3):
        raise FrameError(f"frame must be (H, W) or (H, W, C), got shape {image.shape}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels not in (1, 3, 4):
        raise FrameError(
            f"frame has {channels} channels; accepted are 1 (grey), 3 (BGR) and 4 (BGRA)"
        )
    image = _to_uint8(image)
    if channels == 1:
        return cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2BGR)
    if channels == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


_warned_uint16 = False


def _to_uint8(image: np.ndarray) -> np.ndarray:
    global _warned_uint16
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        if not _warned_uint16:
            log.warning("16-bit frames are scaled to 8 bits by 255/65535 (full-range assumed)")
            _warned_uint16 = True
        return cv2.convertScaleAbs(image, alpha=255.0 / 65535.0)
    if image.dtype in (np.float32, np.float64):
        # min and max propagate NaN and show inf, so no frame-sized temporaries are needed:
        # a 48 MP float64 frame took 2.3 GB more memory through isfinite/rint/astype
        lo, hi = float(image.min()), float(image.max())
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise FrameError("frame contains NaN or inf; pass finite values in [0, 1]")
        if lo < 0.0 or hi > 1.0:
            raise FrameError(
                f"float frames must lie in [0, 1], this one spans [{lo:.4g}, {hi:.4g}]; "
                "pass uint8 images, or scale to [0, 1]"
            )
        # x * 255 rounded (half to even), a band of rows at a time: temporaries stay ~32 MB
        out = np.empty(image.shape, np.uint8)
        rows = max(1, (1 << 22) // max(1, image[0].size))
        for r in range(0, image.shape[0], rows):
            out[r : r + rows] = np.rint(image[r : r + rows] * 255.0)
        return out
    raise FrameError(f"frame dtype {image.dtype} is not supported (uint8, uint16, float32/64 in [0, 1])")


_REMAP_LIMIT = 32767  # cv2.remap: frame sides must stay below SHRT_MAX


class Undistorter:
    """Undistorts frames or single crops of one camera, its intrinsics scaled once per frame size.

    The runtime undistorts only the crops it feeds the network (`crop`): one remap of S x S
    pixels, sampled straight from the distorted frame, instead of a remap of the whole frame and
    a second resampling into the crop (7.7x less time for one 128 px crop of a 640x480 frame:
    `python -m benchmarks.crop_undistort`). Whole frames (`__call__`) are undistorted only for
    what shows them (Rerun, drawn overlays, the tracker's appearance check).
    """

    def __init__(self, intrinsics: CameraIntrinsics) -> None:
        self.intrinsics = intrinsics
        self._cams: dict[tuple[int, int], CameraIntrinsics] = {}
        # per frame size: the whole-frame remap tables, built on the first whole frame
        self._maps: dict[tuple[int, int], tuple] = {}

    def intrinsics_for(self, width: int, height: int) -> CameraIntrinsics:
        """The intrinsics scaled to a frame size (IntrinsicsError for another aspect ratio)."""
        cam = self._cams.get((width, height))
        if cam is None:
            cam = self._cams[(width, height)] = self.intrinsics.scaled_to(width, height)
        return cam

    def check_frame(self, width: int, height: int) -> None:
        """Raise now what undistorting a frame of this size would raise (FrameError,
        IntrinsicsError), so that a frame with no box still gets its error in its turn."""
        self._distorting(width, height)

    def _distorting(self, width: int, height: int) -> CameraIntrinsics | None:
        """The frame size's camera when it has distortion to remove, else None."""
        cam = self.intrinsics_for(width, height)
        if not cam.has_distortion:
            return None
        if max(width, height) >= _REMAP_LIMIT:
            raise FrameError(
                f"frame is {width}x{height}: OpenCV cannot undistort frames with a side of "
                f"{_REMAP_LIMIT} px or more; downscale the frames, or pass --no-undistort "
                "(undistort=False) if they are already rectified"
            )
        return cam

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """Undistort a whole (H, W, 3) frame; K stays the camera matrix of the result."""
        h, w = image.shape[:2]
        cam = self._distorting(w, h)
        if cam is None:
            return image
        maps = self._maps.get((w, h))
        if maps is None:
            # fixed-point maps remap about twice as fast as float ones, to 1/32 px
            maps = self._maps[(w, h)] = cv2.initUndistortRectifyMap(
                cam.K, cam.dist, None, cam.K, (w, h), cv2.CV_16SC2)
        return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def crop(self, image: np.ndarray, square: np.ndarray, size: int, angle: float = 0.0) -> np.ndarray:
        """The `size` x `size` crop of the square box (cx, cy, side) [px] of the *undistorted*
        frame, its content turned by `angle` [rad] (`geometry.crop_matrix`), sampled from the
        distorted (H, W, 3) `image` in one remap.

        Equals ``crop(self(image), square, size)`` up to interpolation (one resampling instead of
        two): OpenCV builds the maps of an S x S image seen by the crop's camera, the crop
        affine times K, so its full distortion model applies unchanged. Crop pixels beyond the
        undistorted frame's W x H are black, as in the whole-frame path and in training crops
        (a barrel lens saw something there, but its polynomial, past the calibrated field,
        can fold back and show mirrored pixels).
        """
        h, w = image.shape[:2]
        cam = self._distorting(w, h)
        if cam is None:
            return crop(image, square, size, angle)
        A = crop_matrix(square, size, angle)
        K_crop = np.vstack([A, [0.0, 0.0, 1.0]]) @ cam.K
        m1, m2 = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, K_crop, (size, size), cv2.CV_16SC2)
        out = cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if angle != 0.0:
            out[~_inside_frame(A, size, w, h)] = 0
            return out
        # the frame [-0.5, W - 0.5] x [-0.5, H - 0.5] is an axis-aligned rectangle in the crop
        lo = np.ceil(A[:, 2] + A[0, 0] * -0.5).astype(int)
        hi = np.floor(A[:, 2] + A[0, 0] * (np.array([w, h]) - 0.5)).astype(int) + 1
        (x0, y0), (x1, y1) = np.clip(lo, 0, size), np.clip(hi, 0, size)
        if (x0, y0, x1, y1) != (0, 0, size, size):
            out[:y0], out[y1:], out[:, :x0], out[:, x1:] = 0, 0, 0, 0
        return out


MAX_BOX_FRAMES = 100
"""Largest box side accepted, in frame sides: an object 100x the frame is a unit mistake."""


def check_box(box: Sequence[float], width: int, height: int) -> Box:
    """Validate a (x, y, w, h) [px] box against a frame of `width` x `height`.

    Boxes reaching past the frame edge are fine (their crop is padded); boxes of zero area, not
    overlapping the frame, or more than `MAX_BOX_FRAMES` frames across are refused (a side
    near the float limit would overflow to inf once scaled into a crop square).
    """
    try:
        x, y, w, h = (float(v) for v in box)
    except (TypeError, ValueError):
        raise FrameError(f"a box is 4 numbers (x, y, w, h) [px], got {box!r}") from None
    if not all(np.isfinite((x, y, w, h))):
        raise FrameError(f"box {box!r} contains NaN or inf")
    if w <= 0 or h <= 0:
        raise FrameError(f"box (x={x:g}, y={y:g}, w={w:g}, h={h:g}) has zero or negative area")
    if max(w, h) > MAX_BOX_FRAMES * max(width, height):
        raise FrameError(
            f"box (x={x:g}, y={y:g}, w={w:g}, h={h:g}) is over {MAX_BOX_FRAMES}x the {width}x{height} "
            "frame; boxes are (x, y, w, h) in pixels of the frame"
        )
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise FrameError(
            f"box (x={x:g}, y={y:g}, w={w:g}, h={h:g}) lies outside the {width}x{height} frame"
        )
    return (x, y, w, h)


def _inside_frame(A: np.ndarray, size: int, width: int, height: int) -> np.ndarray:
    """(size, size) bool: the crop pixels whose frame point under the inverse of the 2x3 crop
    map `A` lies in the frame [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
    Ainv = cv2.invertAffineTransform(A)
    g = np.arange(size, dtype=np.float64)
    x = Ainv[0, 0] * g[None, :] + Ainv[0, 1] * g[:, None] + Ainv[0, 2]
    y = Ainv[1, 0] * g[None, :] + Ainv[1, 1] * g[:, None] + Ainv[1, 2]
    return (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)


def crop(image: np.ndarray, square: np.ndarray, size: int, angle: float = 0.0) -> np.ndarray:
    """Resample the square box `square` = (cx, cy, side) [px] of `image` to `size` x `size`,
    its content turned by `angle` [rad] about the centre (`geometry.crop_matrix`; 0 for training).

    Uses `geometry.crop_matrix`, the same map training crops with, so that decoding a crop's
    translation code sees the geometry the network was trained on.
    """
    M = crop_matrix(square, size, angle)
    return cv2.warpAffine(
        image, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


class Normalizer:
    """(B, S, S, 3) uint8 BGR crops -> (B, 3, S, S) float32 network input, per the metadata."""

    def __init__(self, metadata: ModelMetadata) -> None:
        if metadata.colour not in ("RGB", "BGR"):
            raise FrameError(f"model colour order {metadata.colour!r} is not RGB or BGR")
        mean = np.asarray(metadata.mean, dtype=np.float32)
        std = np.asarray(metadata.std, dtype=np.float32)
        self.rgb = metadata.colour == "RGB"
        # (x / 255 - mean) / std as one multiply-add per channel, in the model's channel order
        self.scale = (1.0 / (255.0 * std)).reshape(1, 3, 1, 1)
        self.offset = (-mean / std).reshape(1, 3, 1, 1)

    def __call__(self, crops: np.ndarray) -> np.ndarray:
        x = crops[..., ::-1] if self.rgb else crops  # frames are BGR
        x = np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32)
        x *= self.scale
        x += self.offset
        return x


class Preprocessor:
    """Frames and boxes to a batch for `PoseSession.infer`.

    Args:
        metadata: the model's metadata (input size, crop scale, colour order, mean/std).
        intrinsics: the camera; with `undistort`, each crop is sampled from the undistorted
            frame (boxes are in undistorted pixels), without undistorting the whole frame.
        undistort: whether to undistort (frames already rectified need not be).
    """

    def __init__(
        self,
        metadata: ModelMetadata,
        intrinsics: CameraIntrinsics | None = None,
        undistort: bool = True,
    ) -> None:
        self.metadata = metadata
        self.size = metadata.input_size
        self.normalize = Normalizer(metadata)
        self.undistorter = Undistorter(intrinsics) if intrinsics is not None and undistort else None

    def prepare_frame(self, image: np.ndarray) -> np.ndarray:
        """Check and convert a frame -> (H, W, 3) uint8 BGR, still distorted: `crop_boxes`
        undistorts only the crops, and `undistort_frame` the whole frame for display. A uint8
        BGR frame comes back as the same array, not a copy."""
        image = to_bgr_uint8(image)
        if self.undistorter is not None:
            self.undistorter.check_frame(image.shape[1], image.shape[0])
        return image

    def undistort_frame(self, image: np.ndarray) -> np.ndarray:
        """A prepared (H, W, 3) frame undistorted whole (itself without undistortion)."""
        return self.undistorter(image) if self.undistorter is not None else image

    def crop_boxes(
        self, image: np.ndarray, boxes: Sequence[Box] | None, crops_per_box: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Crop and normalize boxes of a prepared frame.

        Args:
            image: (H, W, 3) uint8 BGR frame from `prepare_frame` (distorted; each crop is
                undistorted here).
            boxes: (x, y, w, h) [px] boxes in the undistorted frame; None for one crop of the
                whole frame (the square around it, no crop_scale margin).
            crops_per_box: N test-time crops of each box (`runtime.test_time_crops`), the
                nominal square first.

        Returns:
            batch: (B * N, 3, S, S) float32 network input.
            squares: (B * N, 3) square crop boxes (cx, cy, side) [px] for decoding.
        """
        h, w = image.shape[:2]
        if boxes is None:
            squares = [square_box(0.0, 0.0, float(w), float(h), 1.0)]
        else:
            scale = self.metadata.crop_scale
            squares = [square_box(*check_box(b, w, h), scale) for b in boxes]
        squares = np.array(squares, dtype=np.float64).reshape(-1, 3)
        angles = np.zeros(len(squares))
        if crops_per_box != 1:
            squares = shifted_squares(squares, crops_per_box)
            angles = np.tile(crop_angles(crops_per_box), len(squares) // crops_per_box)
        S = self.size
        crops = np.empty((len(squares), S, S, 3), dtype=np.uint8)
        take = self.undistorter.crop if self.undistorter is not None else crop
        for i, sq in enumerate(squares):
            crops[i] = take(image, sq, S, float(angles[i]))
        return self.normalize(crops), squares

    def __call__(
        self, image: np.ndarray, boxes: Sequence[Box] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`prepare_frame` then `crop_boxes`: returns (batch, squares, prepared (distorted) frame)."""
        frame = self.prepare_frame(image)
        batch, squares = self.crop_boxes(frame, boxes)
        return batch, squares, frame
