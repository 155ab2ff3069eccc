"""Frame and boxes in, poses out: preprocess, inference, postprocess, with per-stage timings."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from runtime.errors import PoselectrError
from runtime.geometry import crop_geometry
from runtime.intrinsics import CameraIntrinsics
from runtime.postprocess import Detection, Pose, decode_outputs
from runtime.preprocess import Preprocessor
from runtime.session import PoseSession
from runtime.sources import Frame
from runtime.test_time_crops import check_turns

STAGES = ("capture", "preprocess", "inference", "postprocess")


@dataclass
class StageTimings:
    """One frame's time per stage [ms]; capture is how long the source made us wait."""

    capture: float = 0.0
    preprocess: float = 0.0
    inference: float = 0.0
    postprocess: float = 0.0

    @property
    def total(self) -> float:
        """[ms] all stages."""
        return self.capture + self.preprocess + self.inference + self.postprocess

    def as_dict(self) -> dict[str, float]:
        """``{"capture_ms": ..., ..., "total_ms": ...}``."""
        d = {f"{s}_ms": round(getattr(self, s), 3) for s in STAGES}
        d["total_ms"] = round(self.total, 3)
        return d


@dataclass
class PipelineStats:
    """Running per-stage totals [ms] over the frames processed so far."""

    frames: int = 0
    crops: int = 0
    sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    maxima: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))

    def add(self, timings: StageTimings, crops: int) -> None:
        self.frames += 1
        self.crops += crops
        for s in STAGES:
            v = getattr(timings, s)
            self.sums[s] += v
            self.maxima[s] = max(self.maxima[s], v)

    def mean(self, stage: str) -> float:
        """Mean time [ms] of a stage per frame."""
        return self.sums[stage] / self.frames if self.frames else 0.0

    @property
    def fps(self) -> float:
        """Frames per second through all stages, capture included (0 before any frame)."""
        total = sum(self.sums.values())
        return 1e3 * self.frames / total if total > 0 else 0.0

    @property
    def processing_fps(self) -> float:
        """Frames per second the pipeline could sustain if capture cost nothing."""
        total = sum(self.sums[s] for s in STAGES if s != "capture")
        return 1e3 * self.frames / total if total > 0 else 0.0

    def summary(self) -> str:
        """One line: mean ms per stage, FPS with and without capture."""
        split = " | ".join(f"{s} {self.mean(s):.2f}" for s in STAGES)
        return (
            f"{self.frames} frames, {self.crops} crops; mean ms: {split}; "
            f"{self.fps:.1f} FPS ({self.processing_fps:.1f} without capture)"
        )


class PosePipeline:
    """Poses for the boxes of a frame.

    Args:
        session: the loaded model.
        intrinsics: the camera; scaled to each frame's size (same aspect ratio). When None,
            each frame must carry its own K (synthetic sources) and is not undistorted.
        undistort: undistort each crop (and `last_image`); skip for already rectified images.
        test_time_crops: crops per box whose poses are averaged (`runtime.test_time_crops`):
            1 (the default), 4 (the box turned by right angles) or 5 (shifted), for more
            accuracy at N x the inference.

    Attributes:
        stats: running timings.
        last_timings: the timings of the latest frame.
        last_image: the latest frame, undistorted, BGR uint8 (H, W, 3): what the poses and
            boxes refer to. Only the crops are undistorted to estimate poses; the whole frame is
            undistorted on the first read of this attribute, so a loop that never shows frames
            never pays for it. That read samples the array given to `process` (uint8 BGR frames
            are not copied): do not write into it before reading `last_image`.
        last_size: (width, height) [px] of the latest frame.
        last_K: (3, 3) camera matrix [px] the latest poses were decoded with.
    """

    def __init__(
        self,
        session: PoseSession,
        intrinsics: CameraIntrinsics | None = None,
        undistort: bool = True,
        test_time_crops: int = 1,
    ) -> None:
        self.test_time_crops = check_turns(test_time_crops, session.metadata.camera_roll,
                                           str(getattr(session, "path", "the model")))
        self.session = session
        self.metadata = session.metadata
        self.intrinsics = intrinsics
        self.preprocessor = Preprocessor(self.metadata, intrinsics, undistort)
        self.stats = PipelineStats()
        self.last_timings = StageTimings()
        self.last_K: np.ndarray | None = None
        self.last_size: tuple[int, int] | None = None
        self._frame: np.ndarray | None = None  # the latest prepared (distorted) frame
        self._undistorted: np.ndarray | None = None
        self._K: dict[tuple[int, int], np.ndarray] = {}  # scaled camera matrix per frame size

    def detections(
        self, boxes: Sequence[Detection | tuple] | None
    ) -> list[Detection]:
        """Normalize boxes to `Detection`s; None means one whole-frame crop of the only object.

        Raises:
            PoselectrError: no boxes for a model that knows several objects, or an unknown
                object id.
        """
        if boxes is None:
            if len(self.metadata.objects) != 1:
                ids = ", ".join(str(o.obj_id) for o in self.metadata.objects)
                raise PoselectrError(
                    f"the model knows {len(self.metadata.objects)} objects ({ids}); give boxes "
                    "saying which object is where"
                )
            return [Detection(self.metadata.objects[0].obj_id, None)]
        out = []
        for b in boxes:
            det = b if isinstance(b, Detection) else Detection(*b)
            self.metadata.object_index(int(det.obj_id))  # refuses ids the model does not know
            out.append(det)
        return out

    def camera_matrix(self, width: int, height: int, frame_K: np.ndarray | None) -> np.ndarray:
        """(3, 3) camera matrix [px] for a frame of this size."""
        if self.intrinsics is not None:
            if (width, height) not in self._K:
                self._K[(width, height)] = self.intrinsics.scaled_to(width, height).K
            return self._K[(width, height)]
        if frame_K is not None:
            return np.asarray(frame_K, dtype=np.float64)
        raise PoselectrError("no camera intrinsics: pass a calibration file (--intrinsics)")

    def process(
        self,
        frame: Frame | np.ndarray,
        boxes: Sequence[Detection | tuple] | None = None,
    ) -> list[Pose]:
        """Estimate the poses of the boxed objects in a frame.

        Args:
            frame: a `Frame` from a source, or a bare (H, W[, C]) image.
            boxes: `Detection`s or ``(obj_id, (x, y, w, h))`` tuples [px]; None for one
                whole-frame crop of the model's only object. An empty list gives no poses.

        Returns:
            One `Pose` per box, in order.
        """
        capture_ms = frame.capture_ms if isinstance(frame, Frame) else 0.0
        frame_K = frame.K if isinstance(frame, Frame) else None
        image = frame.image if isinstance(frame, Frame) else frame
        t0 = time.perf_counter()
        dets = self.detections(boxes)
        prepared = self.preprocessor.prepare_frame(image)
        h, w = prepared.shape[:2]
        K = self.camera_matrix(w, h, frame_K)
        if dets:
            whole = [d.box is None for d in dets]
            if any(whole) and not all(whole):
                raise PoselectrError("mix of whole-frame and boxed detections in one frame")
            n = self.test_time_crops
            batch, squares = self.preprocessor.crop_boxes(
                prepared, None if whole[0] else [d.box for d in dets], n
            )
            if whole[0] and len(dets) > 1:  # one frame's crops for each detection
                batch = np.tile(batch, (len(dets), 1, 1, 1))
                squares = np.tile(squares, (len(dets), 1))
            index = np.repeat([self.metadata.object_index(int(d.obj_id)) for d in dets], n).astype(np.int64)
        t1 = time.perf_counter()
        outputs = (self.session.infer(batch, index, crop_geometry(K, squares) if self.metadata.crop_geometry else None)
                   if dets else np.zeros((0, 12), np.float32))
        t2 = time.perf_counter()
        poses = (decode_outputs(outputs, dets, squares, K, self.metadata, (w, h), batch, self.test_time_crops)
                 if dets else [])
        t3 = time.perf_counter()
        self.last_timings = StageTimings(
            capture=capture_ms,
            preprocess=(t1 - t0) * 1e3,
            inference=(t2 - t1) * 1e3,
            postprocess=(t3 - t2) * 1e3,
        )
        self.stats.add(self.last_timings, len(dets) * self.test_time_crops)  # the crops the network ran
        self._frame, self._undistorted = prepared, None
        self.last_K, self.last_size = K, (w, h)
        return poses

    @property
    def last_image(self) -> np.ndarray | None:
        """The latest frame, undistorted on its first read (see the class docstring)."""
        if self._undistorted is None and self._frame is not None:
            self._undistorted = self.preprocessor.undistort_frame(self._frame)
        return self._undistorted
