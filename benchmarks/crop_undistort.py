"""Undistorting the whole frame vs only the crop: the runtime's preprocessing cost per box.

    python -m benchmarks.crop_undistort [--runs 500] [--size 128] [--frame 640x480]

Until Dec 17 the runtime (runtime/preprocess.py) undistorted every frame with one `cv2.remap`
over all of it, then `cv2.warpAffine`d each box to an S x S crop: for one 128x128 crop of a
640x480 frame the remap resamples 19x the pixels the network will see. The alternatives sample
the distorted frame once, straight into the crop: for each crop pixel, the undistorted frame
point it shows (the inverse crop affine), pushed through the lens model (K, dist) to where it
lies in the distorted frame; one `cv2.remap` of S x S. Two ways to build those maps: in numpy
(5 coefficients), and OpenCV's `initUndistortRectifyMap` asked for an S x S image seen by the
crop's camera (the crop affine times K; every distortion model), which the runtime now uses.

Prints the time of each path per box (interleaved runs) and how far their crops differ (mean
and max absolute 8-bit difference, which a single resampling instead of two makes nonzero).
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

from runtime.geometry import crop_matrix, square_box
from runtime.intrinsics import CameraIntrinsics
from runtime.preprocess import Undistorter, crop


def crop_maps(K: np.ndarray, dist: np.ndarray, square: np.ndarray, size: int):
    """(map_x, map_y) float32 (S, S): where each crop pixel lies in the distorted frame."""
    M = np.vstack([crop_matrix(square, size), [0.0, 0.0, 1.0]])
    Minv = np.linalg.inv(M)
    u, v = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
    px = Minv[0, 0] * u + Minv[0, 2]  # the crop affine is a scale + shift: no cross terms
    py = Minv[1, 1] * v + Minv[1, 2]
    x = (px - K[0, 2]) / K[0, 0]  # undistorted frame pixel -> normalized camera coordinates
    y = (py - K[1, 2]) / K[1, 1]
    k1, k2, p1, p2, k3 = (list(dist) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return ((xd * K[0, 0] + K[0, 2]).astype(np.float32), (yd * K[1, 1] + K[1, 2]).astype(np.float32))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=500)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--frame", default="640x480")
    p.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (the runtime's default: OpenCV's)")
    a = p.parse_args(argv)
    cv2.setNumThreads(a.threads)
    W, H = (int(v) for v in a.frame.split("x"))
    K = np.array([[600.0 * W / 640, 0, W / 2], [0, 600.0 * W / 640, H / 2], [0, 0, 1]])
    dist = np.array([-0.12, 0.05, 0.001, -0.001, 0.0])
    cam = CameraIntrinsics(K, dist, W, H)
    rng = np.random.default_rng(0)
    frame = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 3.0)
    square = square_box(240.0 * W / 640, 160.0 * H / 480, 160.0 * W / 640, 150.0 * H / 480, 1.2)
    und = Undistorter(cam)
    und(frame)  # builds the frame's remap tables once, as the runtime caches them

    def full():
        return crop(und(frame), square, a.size)

    def direct():
        mx, my = crop_maps(K, dist, square, a.size)  # the box moves every frame: maps per box
        return cv2.remap(frame, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def crop_camera():
        # OpenCV's own map builder, asked for an S x S image seen by the crop's camera
        K_crop = np.vstack([crop_matrix(square, a.size), [0.0, 0.0, 1.0]]) @ K
        m1, m2 = cv2.initUndistortRectifyMap(K, dist, None, K_crop, (a.size, a.size), cv2.CV_16SC2)
        return cv2.remap(frame, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    paths = {"full-frame remap + warpAffine (the runtime before)": full, "crop-only remap": direct,
             "crop-only, crop camera maps (the runtime now)": crop_camera}
    times = {k: [] for k in paths}
    for _ in range(20):
        for f in paths.values():
            f()
    for _ in range(a.runs):
        for k, f in paths.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    diff = np.abs(full().astype(np.int16) - direct().astype(np.int16))
    diff_cam = np.abs(full().astype(np.int16) - crop_camera().astype(np.int16))
    base = np.median(times[next(iter(paths))])
    print(f"### {W}x{H} frame, one {a.size}x{a.size} crop, OpenCV threads {a.threads}, {a.runs} interleaved runs\n")
    print("| path | p50 ms | p90 ms | x before |")
    print("|---|---:|---:|---:|")
    for k, v in times.items():
        print(f"| {k} | {np.median(v):.3f} | {np.percentile(v, 90):.3f} | {np.median(v) / base:.2f} |")
    print(f"\ncrops differ by {diff.mean():.2f} mean, {diff.max()} max (8-bit levels; the "
          "runtime's path resamples twice, the crop-only path once)")
    print(f"crop camera maps: {diff_cam.mean():.2f} mean, {diff_cam.max()} max")
    return 0


if __name__ == "__main__":
    sys.exit(main())
