"""Network outputs to poses: SO(3) projection and translation decoding with the camera K.

A row the model got wrong in a way that cannot be a pose (NaN/inf, or an object decoded behind
the camera) comes back as a `Pose` with ``valid=False``, NaN R and t and the reason, so one bad
crop neither aborts the frame nor passes as a measurement.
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
        crop: (cx, cy, side) [px] square box the network saw.
        score: the detection's confidence (1.0 where none was given).
        valid: False when the output could not be a pose; `reason` says why.
        reason: empty when valid.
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


def decode_outputs(
    outputs: np.ndarray,
    detections: Sequence[Detection],
    squares: np.ndarray,
    K: np.ndarray,
    metadata: ModelMetadata,
    frame_size: tuple[int, int] | None = None,
    crops: np.ndarray | None = None,
) -> list[Pose]:
    """Turn a batch of network outputs into poses.

    Args:
        outputs: (B, 12) raw network outputs.
        detections: the B detections the crops came from.
        squares: (B, 3) square crop boxes (cx, cy, side) [px].
        K: (3, 3) camera matrix [px] of the (undistorted) frame.
        metadata: the model's metadata (translation mode, object names, depth corrections,
            box refinements).
        frame_size: (W, H) [px] of the frame, so the box refinement leaves out box sides on
            its edge; None: no edge check.
        crops: (B, 3, S, S) the network's inputs, for the paint check of the objects that carry
            one (`runtime.paint_check`); None: no paint check.

    Returns:
        B poses in input order; rows that cannot be poses are flagged ``valid=False``.
    """
    outputs = np.asarray(outputs, dtype=np.float64)
    squares = np.asarray(squares, dtype=np.float64).reshape(-1, 3)
    B = len(detections)
    if outputs.shape != (B, 12) or squares.shape != (B, 3):
        raise ValueError(
            f"{B} detections need (B, 12) outputs and (B, 3) boxes, got {outputs.shape} and "
            f"{squares.shape}"
        )
    if crops is not None:
        crops = np.asarray(crops)
        S = metadata.input_size
        if crops.shape != (B, 3, S, S):
            raise ValueError(f"{B} detections need ({B}, 3, {S}, {S}) crops (the network's inputs), "
                             f"got {crops.shape}")
    R = np.full((B, 3, 3), np.nan)
    t = np.full((B, 3), np.nan)
    finite = np.all(np.isfinite(outputs), axis=1)
    # a rotation block of zeros has no nearest rotation (SVD picks an arbitrary one)
    degenerate = finite & (np.linalg.norm(outputs[:, :9], axis=1) < 1e-12)
    ok = finite & ~degenerate
    if ok.any():
        ids = [d.obj_id for d, k in zip(detections, ok) if k]
        R[ok], t[ok] = decode_pose(outputs[ok], K, squares[ok], metadata.translation,
                                   metadata.rotation, depth_coefficients(metadata.objects, ids))
        boxed = np.array([d.box is not None and not d.tracked for d in detections]) & ok
        if boxed.any():
            rows = np.flatnonzero(boxed)
            t[rows], _ = refine_batch(R[rows], t[rows], [detections[i].obj_id for i in rows], K,
                                      np.array([detections[i].box for i in rows], np.float64),
                                      metadata.objects, frame_size)
        if crops is not None:
            rows = np.flatnonzero(ok)
            rgb = crops[:, ::-1] if metadata.colour.upper() == "BGR" else crops  # the paint is RGB
            R[rows], _ = resolve_batch(R[rows], t[rows], [detections[i].obj_id for i in rows],
                                       rgb[rows], K, squares[rows], metadata.objects)
    names = {o.obj_id: o.name for o in metadata.objects}
    poses = []
    for i, det in enumerate(detections):
        reason = ""
        if not finite[i]:
            reason = "model output contains NaN or inf"
        elif degenerate[i]:
            reason = "model output rotation is all zeros"
        elif not np.all(np.isfinite(t[i])):
            xyz = ", ".join(f"{v:.4g}" for v in t[i])
            reason = f"decoded translation ({xyz}) m overflows: the model output is out of range"
        elif not t[i, 2] > 0:
            xyz = ", ".join(f"{v:.4g}" for v in t[i])
            reason = f"decoded translation ({xyz}) m is not in front of the camera"
        valid = not reason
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
                reason=reason,
                raw=outputs[i].copy(),
            )
        )
    return poses
