"""Camera intrinsics and lens distortion from checkerboard photographs (OpenCV).

The board is given by its *inner* corner count ``cols x rows`` (OpenCV's ``patternSize``; a
"9x6" board has 10 x 7 squares) and its square side. Object points are in metres, like every
length inside poselectr, so the extrinsics OpenCV returns are in metres too; the intrinsics are
in pixels and do not depend on the square size at all (a wrong ``--square-mm`` only scales the
board poses).

Images that cannot be read, show no complete board, or have another resolution than the rest
are rejected with a reason and skipped, never silently: a calibration quietly built from three
of thirty photographs is worse than an error.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from runtime.errors import PoselectrError
from runtime.intrinsics import CameraIntrinsics

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
MIN_IMAGES = 5
# Corner detection time grows with the image area and mostly buys nothing above ~1.3 MP: detect
# on a downscaled copy and refine at full resolution with cornerSubPix instead.
_DETECT_MAX_SIDE = 1280


class CalibrationError(PoselectrError, ValueError):
    """The images or flags do not allow a trustworthy calibration."""


@dataclass(frozen=True)
class RejectedImage:
    """An input image that took no part in the calibration, and why."""

    path: str
    reason: str


@dataclass(frozen=True)
class CalibrationResult:
    """Result of `calibrate_images`.

    Attributes:
        K: (3, 3) camera matrix [px].
        dist: (5,) distortion coefficients (k1, k2, p1, p2, k3), OpenCV / ROS plumb_bob order.
        width: image width [px]; height: image height [px].
        rms: reprojection RMS over all corners of all used images [px] (OpenCV's return value).
        per_image: (path, RMS reprojection error [px]) for each used image, input order.
        rejected: images that were skipped, with the reason.
        std_intrinsics: (4,) standard deviations of (fx, fy, cx, cy) [px] as OpenCV estimates
            them from the residuals; large values mean the views do not constrain the camera.
        board: (cols, rows) inner corners; square: square side [m].
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms: float
    per_image: tuple[tuple[str, float], ...]
    rejected: tuple[RejectedImage, ...]
    std_intrinsics: np.ndarray
    board: tuple[int, int]
    square: float
    rvecs: tuple[np.ndarray, ...] = field(default=(), repr=False)
    tvecs: tuple[np.ndarray, ...] = field(default=(), repr=False)

    def view_spread_deg(self) -> float:
        """The largest angle between two views' board normals [deg] (0 for one view).

        Zhang's calibration needs the board's plane at different tilts: views whose planes are
        all parallel (one photograph many times, a board only slid or turned in its plane) fit
        tightly and still leave the focal length unconstrained, which neither the RMS nor
        OpenCV's standard deviations show.
        """
        import cv2

        normals = np.array([cv2.Rodrigues(np.asarray(r, dtype=np.float64).reshape(3, 1))[0][:, 2]
                            for r in self.rvecs]).reshape(-1, 3)
        cos = np.clip(normals @ normals.T, -1.0, 1.0)
        return float(np.degrees(np.arccos(cos.min()))) if len(normals) else 0.0

    def intrinsics(self) -> CameraIntrinsics:
        """The calibrated camera as the runtime's `CameraIntrinsics` (for saving / loading)."""
        return CameraIntrinsics(K=self.K, dist=self.dist, width=self.width, height=self.height)

    def summary(self) -> str:
        """Human-readable report: K, distortion, RMS, per-image errors and rejected images."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        sfx, sfy, scx, scy = self.std_intrinsics
        lines = [
            f"image size   {self.width} x {self.height} px",
            f"board        {self.board[0]}x{self.board[1]} inner corners, "
            f"square {self.square * 1000:g} mm",
            f"used images  {len(self.per_image)}, rejected {len(self.rejected)}",
            f"fx, fy       {fx:.3f} +- {sfx:.3f}, {fy:.3f} +- {sfy:.3f} px",
            f"cx, cy       {cx:.3f} +- {scx:.3f}, {cy:.3f} +- {scy:.3f} px",
            "dist         " + " ".join(f"{v:+.6f}" for v in self.dist) + "  (k1 k2 p1 p2 k3)",
            f"RMS          {self.rms:.4f} px",
            "per-image reprojection RMS [px]:",
        ]
        worst = max((e for _, e in self.per_image), default=0.0)
        for path, err in self.per_image:
            flag = "  <- worst" if err == worst and len(self.per_image) > 1 else ""
            lines.append(f"  {err:8.4f}  {path}{flag}")
        if self.rejected:
            lines.append("rejected images:")
            lines.extend(f"  {r.path}: {r.reason}" for r in self.rejected)
        return "\n".join(lines)


def parse_board(text: str) -> tuple[int, int]:
    """Parse an inner-corner count such as ``"9x6"`` into (cols, rows).

    Raises:
        CalibrationError: the text is not ``<int>x<int>`` with both at least 2.
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text)
    if not m:
        raise CalibrationError(
            f"board {text!r} is not COLSxROWS; give the inner corner count, e.g. --board 9x6 "
            "for a board of 10 x 7 squares"
        )
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 2 or rows < 2:
        raise CalibrationError(f"board {text!r} needs at least 2x2 inner corners")
    return cols, rows


def board_points(board: tuple[int, int], square: float) -> np.ndarray:
    """Inner corners of the board in its own plane, OpenCV's detection order.

    Args:
        board: (cols, rows) inner corners.
        square: square side [m].

    Returns:
        (cols * rows, 3) float32 points [m], z = 0, row-major (x fastest).
    """
    cols, rows = board
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64)
    pts = np.zeros((cols * rows, 3), dtype=np.float32)
    pts[:, :2] = grid * square
    return pts


def find_corners(gray: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Detect and sub-pixel refine the inner corners of a checkerboard.

    Args:
        gray: (H, W) uint8 image.
        board: (cols, rows) inner corners.

    Returns:
        (cols * rows, 2) float32 corner positions [px], or None when no complete board is found.
    """
    h, w = gray.shape
    scale = min(1.0, _DETECT_MAX_SIDE / max(h, w))
    small = gray if scale == 1.0 else cv2.resize(gray, None, fx=scale, fy=scale,
                                                 interpolation=cv2.INTER_AREA)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(small, board, flags=flags)
    if not found:
        # The sector-based detector copes with blur and uneven light the classic one misses.
        found, corners = cv2.findChessboardCornersSB(small, board, flags=cv2.CALIB_CB_EXHAUSTIVE)
        if not found:
            return None
    corners = corners.reshape(-1, 1, 2).astype(np.float32)
    if scale != 1.0:
        # Pixel centres, not corners, scale: x_full = (x_small + 0.5) / s - 0.5.
        corners = (corners + 0.5) / scale - 0.5
    # The refinement window must stay inside one square, or it locks onto the wrong corner.
    pts = corners.reshape(-1, 2)
    cols = board[0]
    step = np.linalg.norm(pts[1:] - pts[:-1], axis=1)
    step = step[(np.arange(1, len(pts)) % cols) != 0]  # neighbours along a row only
    half = int(np.clip(0.4 * float(np.min(step)), 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return corners.reshape(-1, 2)


def list_images(folder: str | Path) -> list[Path]:
    """Image files directly inside `folder`, sorted by name.

    Raises:
        CalibrationError: the folder does not exist or holds no image files.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"image folder {folder} does not exist or is not a folder")
    paths = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise CalibrationError(
            f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}; point --images at the folder "
            "of checkerboard photographs"
        )
    return paths


def calibrate_images(
    paths: Sequence[str | Path],
    board: tuple[int, int],
    square: float,
    *,
    min_images: int = MIN_IMAGES,
    fix_k3: bool = True,
) -> CalibrationResult:
    """Calibrate a camera from checkerboard photographs.

    Args:
        paths: image files; unreadable ones, ones without a complete board and ones whose size
            differs from the most common size are rejected and reported.
        board: (cols, rows) inner corners.
        square: square side [m].
        min_images: fewest usable images accepted; below it the intrinsics are not trustworthy.
        fix_k3: keep k3 at 0 (as ROS's camera_calibration does by default); the sixth-order
            term overfits unless the board reached the image corners in many views.

    Returns:
        The calibration with per-image errors and the rejected images.

    Raises:
        CalibrationError: fewer than `min_images` usable images, or bad arguments.
    """
    if not square > 0:
        raise CalibrationError(f"square size must be positive, got {square} m")
    rejected: list[RejectedImage] = []
    grays: list[tuple[str, np.ndarray]] = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            rejected.append(RejectedImage(str(p), "unreadable (not an image OpenCV can decode)"))
            continue
        grays.append((str(p), img))
    if not grays:
        raise CalibrationError(
            f"none of the {len(paths)} images could be read:\n"
            + "\n".join(f"  {r.path}: {r.reason}" for r in rejected)
        )

    # One camera has one resolution; the majority decides which, so a single stray
    # screenshot cannot veto a whole set.
    sizes = Counter(g.shape for _, g in grays)
    (height, width), _ = sizes.most_common(1)[0]
    obj = board_points(board, square)
    used: list[str] = []
    img_pts: list[np.ndarray] = []
    for path, g in grays:
        if g.shape != (height, width):
            rejected.append(
                RejectedImage(path, f"size {g.shape[1]}x{g.shape[0]} differs from {width}x{height}")
            )
            continue
        corners = find_corners(g, board)
        if corners is None:
            rejected.append(RejectedImage(path, f"no complete {board[0]}x{board[1]} board found"))
            continue
        used.append(path)
        img_pts.append(corners)

    if len(used) < min_images:
        detail = "\n".join(f"  {r.path}: {r.reason}" for r in rejected)
        raise CalibrationError(
            f"only {len(used)} of {len(paths)} images are usable, at least {min_images} are "
            f"needed; photograph the whole {board[0]}x{board[1]} board (inner corners) from more "
            f"angles and distances, or check --board.\n{detail}"
        )

    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-9)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        [obj] * len(used),
        [c.reshape(-1, 1, 2) for c in img_pts],
        (width, height),
        None,
        None,
        flags=flags,
        criteria=criteria,
    )
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()[:5]
    return CalibrationResult(
        K=np.asarray(K, dtype=np.float64),
        dist=np.pad(dist, (0, 5 - dist.size)),
        width=int(width),
        height=int(height),
        rms=float(rms),
        per_image=tuple((p, float(e)) for p, e in zip(used, np.ravel(per_view))),
        rejected=tuple(rejected),
        std_intrinsics=np.asarray(std_in, dtype=np.float64).ravel()[:4],
        board=board,
        square=float(square),
        rvecs=tuple(np.asarray(r).ravel() for r in rvecs),
        tvecs=tuple(np.asarray(t).ravel() for t in tvecs),
    )


def calibrate_folder(
    folder: str | Path, board: tuple[int, int], square: float, **kwargs
) -> CalibrationResult:
    """`calibrate_images` over every image file in `folder` (see `list_images`)."""
    return calibrate_images(list_images(folder), board, square, **kwargs)
