"""Network outputs to poses: SO(3) projection and translation decoding with the camera K.

A row the model got wrong in a way that cannot be a pose (NaN/inf, or an object decoded behind
the camera) comes back as a `Pose` with ``valid=False``, NaN R and t and the reason, so one bad
crop neither aborts the frame nor passes as a measurement. With test-time crops
(`runtime.test_time_crops`) a detection is invalid only when none of its crops gave a pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from runtime.box_fit import refine_batch
from runtime.geometry import decode_pose
from runtime.metadata import ModelMetadata, depth_coefficients
from runtime.paint_check import resolve_batch
from runtime.test_time_crops import check_count, combine_poses, unturn


class Detection(NamedTuple):
    """One object to estimate: which object and where (from a detector or a boxes file).

    ``(obj_id, box)`` tuples are accepted wherever detections are.
    """

    obj_id: int
    box: tuple[float, float, float, float] | None  # (x, y, w, h) [px]; None: the whole frame
    score: float = 1.0  # the detector's confidence; the pose model outputs none
    # the tracker made the box from the previous pose: no measurement of this frame, so the
    # decoder does not refine the translation by it (`runtime.box_fit`)
    tracked: bool = False


@dataclass(frozen=True, eq=False)
class Pose:
    """An estimated model-to-camera pose.

    Attributes:
        obj_id: BOP object id.
        name: the object's name from the metadata.
        R: (3, 3) rotation, model to camera (NaN when not valid).
        t: (3,) translation [m], model origin in camera coordinates (NaN when not valid).
        box: (x, y, w, h) [px] detection box, or None for a whole-frame crop.
        crop: (cx, cy, side) [px] square box the network saw (the nominal one of test-time crops).
        score: the detection's confidence (1.0 where none was given).
        valid: False when the output could not be a pose; `reason` says why.
        reason: empty when valid.
        raw: (12,) the network's output for the crop (the nominal one of test-time crops).
    """

    obj_id: int
    name: str
    R: np.ndarray
    t: np.ndarray
    box: tuple[float, float, float, float] | None
    crop: tuple[float, float, float]
    score: float = 1.0
    valid: bool = True
    reason: str = ""
    raw: np.ndarray = field(default_factory=lambda: np.full(12, np.nan), repr=False)

    def to_dict(self) -> dict:
        """A JSON-ready dict: R row-major nested lists, t [m]; both null for an invalid pose."""
        return {
            "obj_id": self.obj_id,
            "name": self.name,
            "valid": self.valid,
            "reason": self.reason or None,
            "R": self.R.tolist() if self.valid else None,
            "t": self.t.tolist() if self.valid else None,
            "box": list(self.box) if self.box is not None else None,
            "crop": list(self.crop),
            "score": self.score,
        }


def _reason(finite: bool, degenerate: bool, t: np.ndarray) -> str:
    """Why a decoded row is not a pose; empty when it is."""
    if not finite:
        return "model output contains NaN or inf"
    if degenerate:
        return "model output rotation is all zeros"
    if not np.all(np.isfinite(t)):
        xyz = ", ".join(f"{v:.4g}" for v in t)
        return f"decoded translation ({xyz}) m overflows: the model output is out of range"
    if not t[2] > 0:
        xyz = ", ".join(f"{v:.4g}" for v in t)
        return f"decoded translation ({xyz}) m is not in front of the camera"
    return ""


def decode_outputs(
    outputs: np.ndarray,
    detections: Sequence[Detection],
    squares: np.ndarray,
    K: np.ndarray,
    metadata: ModelMetadata,
    frame_size: tuple[int, int] | None = None,
    crops: np.ndarray | None = None,
    crops_per_detection: int = 1,
) -> list[Pose]:
    """Turn a batch of network outputs into poses.

    Args:
        outputs: (B * N, 12) raw network outputs (N = `crops_per_detection`).
        detections: the B detections the crops came from.
        squares: (B * N, 3) square crop boxes (cx, cy, side) [px].
        K: (3, 3) camera matrix [px] of the (undistorted) frame.
        metadata: the model's metadata (translation mode, object names, depth corrections,
            box refinements).
        frame_size: (W, H) [px] of the frame, so the box refinement leaves out box sides on
            its edge; None: no edge check.
        crops: (B * N, 3, S, S) the network's inputs, for the paint check of the objects that
            carry one (`runtime.paint_check`); None: no paint check.
        crops_per_detection: N, the test-time crops of each detection (`runtime.test_time_crops`:
            rows b * N .. b * N + N - 1, the nominal crop first); their poses are averaged
            before the box refinement and the paint check, which read the nominal crop.

    Returns:
        B poses in input order; rows that cannot be poses are flagged ``valid=False`` (with
        several crops, a detection none of whose crops gave a pose, with its nominal crop's
        reason).
    """
    n = check_count(crops_per_detection)
    outputs = np.asarray(outputs, dtype=np.float64)
    squares = np.asarray(squares, dtype=np.float64).reshape(-1, 3)
    B = len(detections)
    rows = B * n
    what = f"{B} detections" + (f" x {n} crops" if n > 1 else "")
    if outputs.shape != (rows, 12) or squares.shape != (rows, 3):
        raise ValueError(
            f"{what} need ({rows}, 12) outputs and ({rows}, 3) boxes, got {outputs.shape} and "
            f"{squares.shape}"
        )
    if crops is not None:
        crops = np.asarray(crops)
        S = metadata.input_size
        if crops.shape != (rows, 3, S, S):
            raise ValueError(f"{what} need ({rows}, 3, {S}, {S}) crops (the network's inputs), "
                             f"got {crops.shape}")
    R = np.full((rows, 3, 3), np.nan)
    t = np.full((rows, 3), np.nan)
    finite = np.all(np.isfinite(outputs), axis=1)
    # a rotation block of zeros has no nearest rotation (SVD picks an arbitrary one)
    degenerate = finite & (np.linalg.norm(outputs[:, :9], axis=1) < 1e-12)
    ok = finite & ~degenerate
    if ok.any():
        ids = np.repeat([d.obj_id for d in detections], n)[ok]
        R[ok], t[ok] = decode_pose(outputs[ok], K, squares[ok], metadata.translation,
                                   metadata.rotation, depth_coefficients(metadata.objects, ids))
    nominal = np.arange(B) * n
    reasons = [_reason(finite[i], degenerate[i], t[i]) for i in nominal]
    if n > 1:
        R, t = combine_poses(*unturn(R, t, K, squares, n), n)
        reasons = ["" if np.all(np.isfinite(t[b])) else r for b, r in enumerate(reasons)]
        squares, outputs = squares[nominal], outputs[nominal]
        crops = None if crops is None else crops[nominal]  # (one crop: no copy on the hot path)
    ok = np.array([not r for r in reasons], bool)
    if ok.any():
        boxed = np.array([d.box is not None and not d.tracked for d in detections]) & ok
        if boxed.any():
            rows_ = np.flatnonzero(boxed)
            t[rows_], _ = refine_batch(R[rows_], t[rows_], [detections[i].obj_id for i in rows_], K,
                                       np.array([detections[i].box for i in rows_], np.float64),
                                       metadata.objects, frame_size)
        if crops is not None:
            rows_ = np.flatnonzero(ok)
            rgb = crops[:, ::-1] if metadata.colour.upper() == "BGR" else crops  # the paint is RGB
            R[rows_], _ = resolve_batch(R[rows_], t[rows_], [detections[i].obj_id for i in rows_],
                                        rgb[rows_], K, squares[rows_], metadata.objects)
    names = {o.obj_id: o.name for o in metadata.objects}
    poses = []
    for i, det in enumerate(detections):
        valid = not reasons[i]
        poses.append(
            Pose(
                obj_id=int(det.obj_id),
                name=names.get(int(det.obj_id), ""),
                R=R[i] if valid else np.full((3, 3), np.nan),
                t=t[i] if valid else np.full(3, np.nan),
                box=tuple(float(v) for v in det.box) if det.box is not None else None,
                crop=tuple(float(v) for v in squares[i]),
                score=float(det.score),
                valid=valid,
                reason=reasons[i],
                raw=outputs[i].copy(),
            )
        )
    return poses
