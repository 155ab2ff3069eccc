"""Draw estimated poses on a frame with OpenCV: projected 3D box, object axes and a label.

Poses are model-to-camera (R, t [m]) in OpenCV camera axes (x right, y down, z forward). Any
object with attributes ``obj_id``, ``name``, ``R`` (3, 3) and ``t`` (3,) [m] is accepted (the
runtime's ``Pose`` is one); an optional ``score`` is shown in the label, and an optional
``valid=False`` (the runtime's mark for an output that is not a pose) skips it.

Box edges and axes are clipped at a near plane in front of the camera before they are projected:
a point behind the camera projects to a mirrored, meaningless pixel, and an edge that crosses the
camera plane would otherwise be drawn across the whole frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from runtime.metadata import ObjectInfo

# Corner i of ObjectInfo.corners() has bits (x, y, z) = (i >> 2 & 1, i >> 1 & 1, i & 1); the 12
# box edges join corners that differ in exactly one bit.
BOX_EDGES: tuple[tuple[int, int], ...] = tuple(
    (a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1
)
# BGR: x red, y green, z blue (the usual RGB-for-XYZ convention).
AXIS_COLOURS_BGR: tuple[tuple[int, int, int], ...] = ((0, 0, 255), (0, 255, 0), (255, 0, 0))
NEAR = 1e-3  # [m] near clipping plane
# Distinct, saturated BGR colours (Tableau 10), picked per object id.
PALETTE_BGR: tuple[tuple[int, int, int], ...] = (
    (180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
    (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23),
)


@runtime_checkable
class PoseLike(Protocol):
    """What drawing and logging need from a pose (the runtime's ``Pose`` satisfies it).

    ``name`` may be missing (the runtime's ``GroundTruthPose``): the object's name is used.
    """

    obj_id: int
    R: np.ndarray  # (3, 3) rotation, model to camera
    t: np.ndarray  # (3,) translation [m]


ObjectsLike = Sequence[ObjectInfo] | Mapping[int, ObjectInfo]


def object_lookup(objects: ObjectsLike) -> dict[int, ObjectInfo]:
    """obj_id -> ObjectInfo from a sequence of ObjectInfo or an existing mapping."""
    if isinstance(objects, Mapping):
        return dict(objects)
    return {o.obj_id: o for o in objects}


def find_object(lookup: Mapping[int, ObjectInfo], pose: PoseLike) -> ObjectInfo:
    """The ObjectInfo of `pose`, or a ValueError naming the ids that are known."""
    try:
        return lookup[int(pose.obj_id)]
    except KeyError:
        known = ", ".join(str(k) for k in lookup)
        raise ValueError(
            f"pose of object id {pose.obj_id} has no ObjectInfo; known ids: {known}"
        ) from None


def palette_colour(obj_id: int) -> tuple[int, int, int]:
    """Stable BGR colour of an object id."""
    return PALETTE_BGR[int(obj_id) % len(PALETTE_BGR)]


def box_segments(obj: ObjectInfo) -> tuple[np.ndarray, np.ndarray]:
    """The 12 edges of the object's 3D box in model coordinates.

    Returns:
        a, b: (12, 3) edge end points [m].
    """
    c = np.asarray(obj.corners(), dtype=np.float64)
    idx = np.asarray(BOX_EDGES)
    return c[idx[:, 0]], c[idx[:, 1]]


def axis_segments(obj: ObjectInfo, scale: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The model's x, y, z axes from its origin, `scale` x diameter long.

    Returns:
        a, b: (3, 3) start and end points [m] (row i is axis i).
    """
    length = scale * float(obj.diameter)
    return np.zeros((3, 3)), np.eye(3) * length


def project_segments(
    a: np.ndarray,
    b: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    near: float = NEAR,
) -> tuple[np.ndarray, np.ndarray]:
    """Transform model-space segments into the camera, clip them at z = `near`, project.

    Args:
        a, b: (M, 3) segment end points in model coordinates [m].
        R: (3, 3) rotation; t: (3,) translation [m]; K: (3, 3) camera matrix [px].
        near: near plane depth [m].

    Returns:
        uv: (M, 2, 2) projected end points [px] (rows where `visible` is False are undefined);
        visible: (M,) bool, False for segments entirely behind the near plane.
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(1, 3)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    pa = np.asarray(a, dtype=np.float64) @ R.T + t
    pb = np.asarray(b, dtype=np.float64) @ R.T + t
    za, zb = pa[:, 2], pb[:, 2]
    visible = (za >= near) | (zb >= near)
    # Move the end point that lies behind the near plane onto it, along the segment.
    dz = np.where(zb != za, zb - za, 1.0)
    s = np.clip((near - za) / dz, 0.0, 1.0)
    crossing = pa + s[:, None] * (pb - pa)
    pa = np.where((za < near)[:, None], crossing, pa)
    pb = np.where((zb < near)[:, None], crossing, pb)
    pts = np.stack([pa, pb], axis=1)  # (M, 2, 3)
    z = np.maximum(pts[..., 2:3], near)
    uv = (pts[..., :2] / z) * K[[0, 1], [0, 1]] + K[:2, 2]
    return uv, visible


def _clip_to_rect(p: np.ndarray, q: np.ndarray, lo: float, hi_x: float, hi_y: float):
    """Liang-Barsky clip of segment p-q [px] to [lo, hi_x] x [lo, hi_y]; None when outside.

    Needed because cv2.line takes int32 pixels and a point just past the near plane projects
    millions of pixels away.
    """
    d = q - p
    t0, t1 = 0.0, 1.0
    for pk, qk in ((-d[0], p[0] - lo), (d[0], hi_x - p[0]), (-d[1], p[1] - lo), (d[1], hi_y - p[1])):
        if pk == 0:
            if qk < 0:
                return None
            continue
        r = qk / pk
        if pk < 0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 > t1:
            return None
    return p + t0 * d, p + t1 * d


def _draw_segments(
    img: np.ndarray, uv: np.ndarray, visible: np.ndarray, colour, thickness: int
) -> None:
    h, w = img.shape[:2]
    pad = 4.0 * max(h, w)
    shift = 4  # sub-pixel precision: coordinates in 1/16 px
    for (p, q), vis in zip(uv, visible):
        if not vis or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            continue
        clipped = _clip_to_rect(p, q, -pad, w + pad, h + pad)
        if clipped is None:
            continue
        p, q = clipped
        cv2.line(
            img,
            tuple(int(round(v * (1 << shift))) for v in p),
            tuple(int(round(v * (1 << shift))) for v in q),
            colour,
            thickness,
            cv2.LINE_AA,
            shift,
        )


def is_drawable(pose: PoseLike) -> bool:
    """False for poses the runtime marked invalid (``valid=False``, NaN R and t) or non-finite."""
    if not getattr(pose, "valid", True):
        return False
    return bool(np.all(np.isfinite(np.asarray(pose.R, dtype=np.float64)))
                and np.all(np.isfinite(np.asarray(pose.t, dtype=np.float64))))


def pose_name(pose: PoseLike, obj: ObjectInfo) -> str:
    """The pose's ``name``, or the object's where the pose has none (ground-truth tuples)."""
    return getattr(pose, "name", None) or obj.name


def pose_label(pose: PoseLike, obj: ObjectInfo) -> str:
    """``name`` or ``name 0.87`` when the pose carries a score."""
    score = getattr(pose, "score", None)
    name = pose_name(pose, obj)
    return name if score is None else f"{name} {float(score):.2f}"


def draw_poses(
    image_bgr: np.ndarray,
    poses: Iterable[PoseLike],
    K: np.ndarray,
    objects: ObjectsLike,
    *,
    colour: tuple[int, int, int] | None = None,
    thickness: int = 2,
    axis_scale: float = 0.5,
    label: bool = True,
) -> np.ndarray:
    """Draw each pose's projected 3D box, its axes and a label on a copy of the frame.

    Args:
        image_bgr: (H, W, 3) uint8 BGR frame (a (H, W) grey frame is converted to BGR). It is
            taken as undistorted: lines are projected with K only.
        poses: model-to-camera poses with obj_id, name, R (3, 3), t (3,) [m] (score optional);
            poses with ``valid=False`` or non-finite R/t are skipped.
        K: (3, 3) camera matrix [px] of the frame.
        objects: the model's objects (ObjectInfo sequence or obj_id -> ObjectInfo mapping).
        colour: BGR box and label colour; None picks a stable colour per object id.
        thickness: line thickness [px].
        axis_scale: axis length as a fraction of the object's diameter.
        label: draw the name (and score) above the box.

    Returns:
        (H, W, 3) uint8 BGR copy with the overlay; the input is not modified.

    Raises:
        ValueError: a pose's obj_id is not among `objects`.
    """
    img = image_bgr.copy() if image_bgr.ndim == 3 else cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    lookup = object_lookup(objects)
    h, w = img.shape[:2]
    for pose in poses:
        obj = find_object(lookup, pose)
        if not is_drawable(pose):
            continue  # an output that is not a pose has nothing to show
        c = colour if colour is not None else palette_colour(obj.obj_id)
        uv, vis = project_segments(*box_segments(obj), pose.R, pose.t, K)
        _draw_segments(img, uv, vis, c, thickness)
        auv, avis = project_segments(*axis_segments(obj, axis_scale), pose.R, pose.t, K)
        for i in range(3):
            _draw_segments(img, auv[i : i + 1], avis[i : i + 1], AXIS_COLOURS_BGR[i], thickness)
        if label and vis.any():
            pts = uv[vis].reshape(-1, 2)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            inside = pts[(pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)]
            if len(inside):
                x, y = float(inside[:, 0].min()), float(inside[:, 1].min())
                _put_label(img, pose_label(pose, obj), int(x), int(y) - 4, c)
    return img


def _put_label(img: np.ndarray, text: str, x: int, y: int, colour) -> None:
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1
    (tw, th), base = cv2.getTextSize(text, font, scale, thick)
    h, w = img.shape[:2]
    x = int(np.clip(x, 0, max(0, w - tw - 1)))
    y = int(np.clip(y, th + 2, h - base - 1))
    # A dark plate keeps the label legible on bright and busy backgrounds alike.
    cv2.rectangle(img, (x - 1, y - th - 2), (x + tw + 1, y + base), (0, 0, 0), cv2.FILLED)
    cv2.putText(img, text, (x, y), font, scale, colour, thick, cv2.LINE_AA)
