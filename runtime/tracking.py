"""Tracking by pose: the crop box of frame n+1 comes from the pose estimated in frame n.

A detection (``--box``, a boxes-file entry, a detector) starts a track for its object; from then
on the object's box comes from its last pose (centred where its outline projects, sized by its
diameter at the pose's depth: `TrackerConfig.size`), so a live camera needs one box
per object, not one per frame. That size is not the silhouette box a detector draws, by a factor
that depends on the object and how it is seen; each track measures the factor once, on its first
pose, against the box that started it, and keeps every later box at the starting box's scale.

A track is dropped (state ``lost``, with the reason) when its pose is invalid, when its box
leaves the frame, when the object jumps further than `TrackerConfig.max_jump` diameters in
one frame, or when two tracks put their objects in the same place (`TrackerConfig.min_separation`):
a track whose box slid onto another object follows that object from then on (the network, told
"can", answers for what the crop shows), an identity swap no per-track check can see, but two
rigid objects cannot overlap in space. The next detection of that object restarts it. A single
bad pose is not yet a lost object: up to `TrackerConfig.patience` frames in a row of invalid or
jumping poses keep the last good box (state ``coasting``) before the track is dropped. One track
per object id.

Optionally (`TrackerConfig.max_appearance`, off by default), the pixels are checked too: a
track's box centre keeps a colour signature (`runtime.appearance`) from its first pose, and a
pose whose box shows colours too far from it is rejected as a jumping pose is (coasting, then
lost): the one check that sees a swap onto an object no other track follows.

numpy only (OpenCV for the appearance check, when it is on); no torch.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from runtime.arg_types import TRACK_SIZES
from runtime.errors import PoselectrError
from runtime.geometry import focal, project_points
from runtime.metadata import ObjectInfo
from runtime.postprocess import Detection, Pose

STARTED, TRACKING, COASTING, LOST = "started", "tracking", "coasting", "lost"


@dataclass(frozen=True)
class TrackerConfig:
    """How boxes follow poses.

    Attributes:
        velocity: predict the next box with the last frame-to-frame motion of the box (constant
            velocity in pixels and scale), else reuse the box of the last pose.
        max_jump: drop a track whose translation moves more than this many object diameters
            between two frames (a pose that jumps is a pose gone wrong, not a fast object).
        min_inside: drop a track when less than this fraction of its box lies in the frame.
        patience: consecutive frames of invalid or jumping poses a track survives on its last
            good box (0: drop at the first).
        size: how a pose sizes the next box. ``depth`` (default): the side is the object's
            diameter seen at the pose's depth (f d / z), so a wrong rotation does not change it,
            and the centre is that of its outline's projected box (`ObjectInfo.outline`: where a
            detector would centre it, as the network was trained), or the projection of its 3D
            box centre for files without outlines; ``pose``: the side from the pose's
            rotation too, the box of the projected outline (of the 3D box's corners without
            outlines): it follows an object that turns end-on, but takes the rotation's errors
            into the box (on the demo's tuning scenes, seeds 1-4, 81.0% tracked ADD(-S) against
            81.9% for ``depth``, both with outlines). Either is kept at the starting box's scale.
        scale_range: bounds of the per-track factor (detector box side / the size above); a
            first pose whose box is off by more is not trusted to set it.
        min_separation: drop one of two tracks whose 3D box centres [m] come closer than this
            times the sum of the two objects' smallest half extents (solid objects touching sit
            at least about that far apart; 0: no check). Of the two, the track that moved more
            this frame (in diameters) is dropped, unless one has just been started by a
            detection, which is then trusted over the other's pose.
        max_appearance: reject a pose whose box centre's colour signature lies further than this
            (Hellinger distance, 0..1) from the track's (`runtime.appearance`; needs the frame
            in `update`); 0 (default): no check.
        appearance_rate: how fast an accepted pose's signature updates the track's (a running
            mean: light and viewpoint change slowly, a swap at once).
    """

    velocity: bool = True
    max_jump: float = 1.0
    min_inside: float = 0.5
    patience: int = 2
    size: str = TRACK_SIZES[0]
    scale_range: tuple[float, float] = (0.2, 1.5)
    min_separation: float = 1.0
    max_appearance: float = 0.0
    appearance_rate: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 <= self.max_appearance <= 1.0:
            raise PoselectrError(f"max_appearance (--track-appearance) is a Hellinger distance in [0, 1] "
                                 f"(0: no check), got {self.max_appearance}")
        if not 0.0 <= self.appearance_rate <= 1.0:
            raise PoselectrError(f"appearance_rate is a fraction in [0, 1], got {self.appearance_rate}")
        if not self.min_separation >= 0:
            raise PoselectrError(f"min_separation is a factor >= 0 (0: no check), got {self.min_separation}")
        if not self.max_jump > 0:
            raise PoselectrError(f"max_jump must be positive (object diameters), got {self.max_jump}")
        if self.size not in TRACK_SIZES:
            raise PoselectrError(f"size is one of {', '.join(TRACK_SIZES)}, got {self.size!r}")
        if self.patience < 0:
            raise PoselectrError(f"patience counts frames (>= 0), got {self.patience}")
        if not 0.0 < self.min_inside <= 1.0:
            raise PoselectrError(f"min_inside is a fraction in (0, 1], got {self.min_inside}")


@dataclass
class Track:
    """One object's track.

    Attributes:
        obj_id: the object.
        state: ``started`` (box from a detection, no pose yet), ``tracking``, ``coasting`` (the
            last pose was rejected; the box is the last good one) or ``lost``.
        box: (x, y, w, h) [px] the box to crop in the next frame.
        poses: poses estimated since the track (re)started.
        restarts: how many times a detection restarted it after it was lost.
        reason: why it was lost (empty otherwise).
    """

    obj_id: int
    state: str
    box: tuple[float, float, float, float]
    poses: int = 0
    restarts: int = 0
    reason: str = ""
    misses: int = 0  # consecutive rejected poses
    scale: float | None = None  # detector box / projected 3D box, measured on the first pose
    t: np.ndarray | None = field(default=None, repr=False)  # last translation [m]
    measured: np.ndarray | None = field(default=None, repr=False)  # last pose's (cx, cy, log side)
    centre: np.ndarray | None = field(default=None, repr=False)  # last 3D box centre [m], camera frame
    step: float = 0.0  # the last pose's move from the one before [diameters]
    signature: np.ndarray | None = field(default=None, repr=False)  # colour signature (appearance)

    @property
    def alive(self) -> bool:
        return self.state != LOST

    def to_dict(self) -> dict:
        """JSON-ready: obj_id, state, box, poses, restarts, reason."""
        return {"obj_id": self.obj_id, "state": self.state, "box": [round(v, 2) for v in self.box],
                "poses": self.poses, "restarts": self.restarts, "reason": self.reason or None}


def projected_box(obj: ObjectInfo, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Axis-aligned box (x, y, w, h) [px] of the object's 3D bounding box at pose (R, t [m])."""
    uv = project_points(np.asarray(obj.corners()), R, t, K)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])


def _box_centre(obj: ObjectInfo) -> np.ndarray:
    """(3,) centre [m] of the object's 3D box, model frame."""
    return np.asarray(obj.bbox_min, dtype=np.float64) + 0.5 * np.asarray(obj.bbox_size, dtype=np.float64)


def _centre_side(box: Sequence[float]) -> np.ndarray:
    x, y, w, h = box
    return np.array([x + 0.5 * w, y + 0.5 * h, max(w, h)])


def _inside_fraction(box: Sequence[float], width: int, height: int) -> float:
    x, y, w, h = box
    iw = max(0.0, min(x + w, width) - max(x, 0.0))
    ih = max(0.0, min(y + h, height) - max(y, 0.0))
    return iw * ih / (w * h) if w > 0 and h > 0 else 0.0


class PoseTracker:
    """Boxes for the next frame from this frame's poses (see the module doc).

    Use per frame: ``boxes = tracker.boxes(detections)``, run the pipeline on `boxes`, then
    ``tracker.update(poses, K, width, height)``.

    Args:
        objects: the model's objects (for their 3D boxes and diameters).
        config: see `TrackerConfig`.
    """

    def __init__(self, objects: Iterable[ObjectInfo], config: TrackerConfig | None = None) -> None:
        self.objects = {o.obj_id: o for o in objects}
        self.config = config or TrackerConfig()
        self.tracks: dict[int, Track] = {}
        self.outlines = {o.obj_id: np.asarray(o.outline, dtype=np.float64).reshape(-1, 3)
                         for o in self.objects.values() if o.outline}

    @property
    def needs_image(self) -> bool:
        """Whether `update` reads the frame (the appearance check is on): pass None otherwise
        and the pipeline never undistorts a whole frame."""
        return self.config.max_appearance > 0

    def boxes(self, detections: Iterable[Detection | tuple] = (), override: bool = False) -> list[Detection]:
        """This frame's boxes: a detection's for each object without a live track (starting or
        restarting it), every live track's for the others.

        Args:
            detections: boxes given for this frame.
            override: the detections are fresh measurements of this frame (a detector's, or a
                boxes-file entry for this frame): they restart the tracks of their objects even
                when alive. Without it (``--box``, a boxes file's ``"*"``) they only start tracks.

        Returns:
            The given detections that were used, in their order, then the other live tracks'.

        Raises:
            PoselectrError: a detection of an object the model does not know, or without a box.
        """
        used: list[int] = []
        for d in detections:
            det = d if isinstance(d, Detection) else Detection(*d)
            if det.obj_id not in self.objects:
                known = ", ".join(str(i) for i in self.objects)
                raise PoselectrError(f"a box names object {det.obj_id}, which the model does not "
                                     f"know ({known})")
            if det.box is None:
                raise PoselectrError("tracking needs a box to start from, not a whole-frame crop")
            old = self.tracks.get(det.obj_id)
            if old is not None and old.alive and not override:
                continue
            restarts = 0 if old is None else old.restarts + (0 if old.alive else 1)
            self.tracks.pop(det.obj_id, None)
            self.tracks[det.obj_id] = Track(det.obj_id, STARTED, tuple(float(v) for v in det.box),
                                            restarts=restarts)
            used.append(det.obj_id)
        rest = [i for i, tr in self.tracks.items() if tr.alive and i not in used]
        return ([Detection(i, self.tracks[i].box) for i in used]
                + [Detection(i, self.tracks[i].box, tracked=True) for i in rest])

    def update(self, poses: Iterable[Pose], K: np.ndarray, width: int, height: int,
               image: np.ndarray | None = None) -> list[Track]:
        """Move each live track to the box of its object's pose in this frame, or drop it.

        Args:
            poses: the poses the pipeline returned for `boxes()`'s boxes.
            K: (3, 3) camera matrix [px] they were decoded with.
            width, height: the frame size [px].
            image: (height, width, 3) uint8 BGR undistorted frame the poses come from (the
                pipeline's `last_image`), for the appearance check; without it the check is
                skipped.

        Returns:
            The tracks lost in this frame.
        """
        cfg = self.config
        lost_before = {i for i, tr in self.tracks.items() if not tr.alive}
        moved: list[Track] = []
        for pose in poses:
            tr = self.tracks.get(pose.obj_id)
            if tr is None or not tr.alive:
                continue
            obj = self.objects[pose.obj_id]
            if not pose.valid:
                self._reject(tr, f"invalid pose ({pose.reason})")
                continue
            t = np.asarray(pose.t, dtype=np.float64)
            if tr.t is not None and np.linalg.norm(t - tr.t) > cfg.max_jump * obj.diameter:
                self._reject(tr, f"pose jumped {np.linalg.norm(t - tr.t) * 1000:.0f} mm in one frame")
                continue
            outline = self.outlines.get(pose.obj_id)
            if outline is not None:
                uv = project_points(outline, pose.R, t, K)
                proj = np.r_[uv.min(axis=0), uv.max(axis=0) - uv.min(axis=0)]
            else:
                proj = projected_box(obj, pose.R, t, K)
            if not np.all(np.isfinite(proj)) or proj[2] <= 0 or proj[3] <= 0:
                self._lose(tr, "the pose projects to no box")
                continue
            cs = _centre_side(proj)
            if cfg.size == "depth":
                if outline is None:
                    cs[:2] = project_points(_box_centre(obj)[None], pose.R, t, K)[0]
                cs[2] = focal(K) * obj.diameter / t[2]
            if tr.scale is None:
                ratio = max(tr.box[2], tr.box[3]) / cs[2]
                tr.scale = float(np.clip(ratio, *cfg.scale_range))
            cs[2] *= tr.scale
            if cfg.max_appearance > 0 and image is not None and not self._looks_the_same(tr, image, cs):
                continue
            measured = np.array([cs[0], cs[1], np.log(cs[2])])
            # constant velocity in (centre, log side): the motion between the last two poses
            nxt = measured + (measured - tr.measured) if cfg.velocity and tr.measured is not None \
                else measured
            side = float(np.exp(nxt[2]))
            box = (float(nxt[0] - 0.5 * side), float(nxt[1] - 0.5 * side), side, side)
            if _inside_fraction(box, width, height) < cfg.min_inside:
                self._lose(tr, "its box left the frame")
                continue
            tr.step = 0.0 if tr.t is None else float(np.linalg.norm(t - tr.t)) / obj.diameter
            tr.centre = np.asarray(pose.R, dtype=np.float64) @ _box_centre(obj) + t
            tr.box, tr.t, tr.measured, tr.state = box, t, measured, TRACKING
            tr.poses, tr.misses, tr.reason = tr.poses + 1, 0, ""
            moved.append(tr)
        if cfg.min_separation > 0:
            self._drop_collisions(moved)
        return [tr for i, tr in self.tracks.items() if not tr.alive and i not in lost_before]

    def _drop_collisions(self, moved: list[Track]) -> None:
        """Of each pair of this frame's poses that overlap in space, drop the less trusted track."""
        for i, a in enumerate(moved):
            for b in moved[i + 1:]:
                if not (a.alive and b.alive):
                    continue
                oa, ob = self.objects[a.obj_id], self.objects[b.obj_id]
                allowed = self.config.min_separation * 0.5 * (min(oa.bbox_size) + min(ob.bbox_size))
                gap = float(np.linalg.norm(a.centre - b.centre))
                if gap >= allowed:
                    continue
                fresh_a, fresh_b = a.poses == 1, b.poses == 1
                drop = b if fresh_a and not fresh_b else a if fresh_b and not fresh_a else \
                    (a if a.step > b.step else b)
                other = ob if drop is a else oa
                self._lose(drop, f"its pose overlaps {other.name}'s ({gap * 1000:.0f} mm between the "
                                 f"centres, {allowed * 1000:.0f} mm at least for solid objects): an "
                                 f"identity swap; the next box of this object restarts it")

    def _looks_the_same(self, tr: Track, image: np.ndarray, cs: np.ndarray) -> bool:
        """The appearance check of a pose whose box is `cs` (centre, side) [px]: first pose sets
        the signature, later ones must stay within `max_appearance` of it (else rejected)."""
        from runtime.appearance import colour_signature, signature_distance

        cfg = self.config
        sig = colour_signature(image, (float(cs[0]), float(cs[1])), float(cs[2]))
        if sig is None:
            return True  # outside the frame: the box check decides
        if tr.signature is None:
            tr.signature = sig
            return True
        d = signature_distance(tr.signature, sig)
        if d > cfg.max_appearance:
            self._reject(tr, f"its box no longer looks like the object it started on (colour distance "
                             f"{d:.2f} > {cfg.max_appearance:.2f}): a swap onto another object or an "
                             "occlusion")
            return False
        tr.signature = (1.0 - cfg.appearance_rate) * tr.signature + cfg.appearance_rate * sig
        return True

    @staticmethod
    def _lose(tr: Track, reason: str) -> None:
        tr.state, tr.reason = LOST, reason

    def _reject(self, tr: Track, reason: str) -> None:
        """A pose not to follow: coast on the last good box, or drop after `patience` of them."""
        tr.misses += 1
        if tr.misses > self.config.patience or tr.measured is None:
            self._lose(tr, reason)
        else:
            tr.state, tr.reason = COASTING, reason
            # no velocity while coasting: the motion that led here is what went wrong
            side = float(np.exp(tr.measured[2]))
            tr.box = (float(tr.measured[0] - 0.5 * side), float(tr.measured[1] - 0.5 * side), side, side)

    def states(self) -> list[dict]:
        """Every track as `Track.to_dict`, in obj_id order."""
        return [self.tracks[i].to_dict() for i in sorted(self.tracks)]
