"""A frame source that renders a moving scene with ground truth: the demo's camera.

Objects drift on smooth, seeded trajectories (slow tumbling, a Lissajous path across the frame,
depth breathing in and out) over one random procedural background, rendered with the same
OpenGL renderer as the data engine, so a model trained on `poselectr synth` data sees the same
kind of image. Each frame carries K and the ground-truth poses; `boxes_for` gives the boxes a
detector would (the tight box of the visible pixels), so the runtime can be run end to end
without a detector. Needs the `train` extra (moderngl) and Mesa EGL.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np

from poselectr.synth.generate import LINEMOD_K
from poselectr.synth.objects import ObjectModel, builtin_objects
from poselectr.synth.render import Light, Placement
from poselectr.synth.scenes import random_background
from runtime.sources import Frame, FrameSource, GroundTruthPose


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


class SyntheticSource(FrameSource):
    """Rendered frames of `objects` moving in front of the camera.

    Args:
        objects: meshes to show (default: the first 3 built-in objects), obj_id = index + 1
            in the built-in order unless `obj_ids` says otherwise.
        frames: how many frames to yield (0: endless).
        width, height: image size [px]; K defaults to LINEMOD's camera at 640x480.
        seed: trajectories and background.
        fps: nominal rate used for timestamps (no sleeping: frames come as fast as rendered).
    """

    name = "synthetic"

    def __init__(self, objects: list[ObjectModel] | None = None, obj_ids: list[int] | None = None,
                 frames: int = 100, width: int = 640, height: int = 480,
                 K: np.ndarray | None = None, seed: int = 0, fps: float = 30.0,
                 depth_range: tuple[float, float] = (0.45, 0.75)) -> None:
        from poselectr.synth.render import Renderer

        self.objects = objects if objects is not None else builtin_objects()[:3]
        self.obj_ids = obj_ids or list(range(1, len(self.objects) + 1))
        self.frames, self.width, self.height, self.fps = frames, width, height, fps
        self.K = np.array(LINEMOD_K if K is None else K, dtype=np.float64)
        if K is None and (width, height) != (640, 480):
            self.K[0] *= width / 640.0
            self.K[1] *= height / 480.0
        rng = np.random.default_rng(seed)
        self.background = random_background(rng, width, height)
        self.light = Light()
        n = len(self.objects)
        self._phase = rng.uniform(0, 2 * np.pi, size=(n, 3))
        self._speed = rng.uniform(0.6, 1.2, size=(n, 3))
        self._axes = rng.normal(size=(n, 3))
        self._R0 = [np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(n)]
        for i, R in enumerate(self._R0):
            if np.linalg.det(R) < 0:
                self._R0[i] = -R
        self._depth = depth_range
        self._renderer = Renderer(self.objects, width, height)
        self._last_ids: np.ndarray | None = None

    def pose(self, i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth (R, t [m]) of object i at frame k."""
        s = k / self.fps
        ph, sp = self._phase[i], self._speed[i]
        near, far = self._depth
        z = near + (far - near) * (0.5 + 0.5 * np.sin(0.35 * sp[2] * s + ph[2]))
        n = len(self.objects)
        # Spread objects across the frame, each wandering around its own lane.
        lane = (i + 0.5) / n - 0.5
        u = self.K[0, 2] + self.width * (0.8 * lane + 0.08 * np.sin(0.5 * sp[0] * s + ph[0]))
        v = self.K[1, 2] + self.height * 0.18 * np.sin(0.4 * sp[1] * s + ph[1])
        t = np.array([(u - self.K[0, 2]) * z / self.K[0, 0], (v - self.K[1, 2]) * z / self.K[1, 1], z])
        R = _axis_angle(self._axes[i], 0.6 * sp[0] * s) @ self._R0[i]
        return R, t

    def _frames(self) -> Iterator[Frame]:
        k = 0
        while not self.frames or k < self.frames:
            start = time.perf_counter()
            poses = [self.pose(i, k) for i in range(len(self.objects))]
            placements = [Placement(mesh=i, R=R, t=t) for i, (R, t) in enumerate(poses)]
            out = self._renderer.render(self.K, placements, self.background, self.light,
                                        list(range(1, len(placements) + 1)))
            self._last_ids = out.ids
            bgr = np.ascontiguousarray(out.rgb[..., ::-1])
            gt = [GroundTruthPose(self.obj_ids[i], R, t) for i, (R, t) in enumerate(poses)]
            yield Frame(image=bgr, index=k, timestamp=k / self.fps,
                        capture_ms=(time.perf_counter() - start) * 1000.0, K=self.K.copy(), gt=gt)
            k += 1

    def boxes_for(self, frame: Frame, min_pixels: int = 30) -> list[tuple[int, tuple[float, ...]]]:
        """(obj_id, (x, y, w, h) [px]) of each object's visible pixels in the last frame."""
        boxes = []
        ids = self._last_ids
        if ids is None:
            return boxes
        for i, obj_id in enumerate(self.obj_ids):
            ys, xs = np.nonzero(ids == i + 1)
            if len(xs) >= min_pixels:
                boxes.append((obj_id, (float(xs.min()), float(ys.min()),
                                       float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1))))
        return boxes

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None
