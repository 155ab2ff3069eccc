"""Log frames, the camera, estimated and ground-truth poses and metrics to Rerun (rerun-sdk 0.41).

Entity layout (one ``frame`` sequence timeline; the camera is the world origin, so poses are
logged exactly as the model-to-camera (R, t [m]) they are, in OpenCV axes)::

    world                               ViewCoordinates RDF (static): x right, y down, z forward
    world/camera/image                  Pinhole (K, resolution) + the frame (JPEG or raw)
    world/camera/image/<track>/<name>   LineStrips2D: the projected 3D box on the frame
    world/camera/<track>/<name>         Transform3D (t [m], R) + Boxes3D (the object's box)
    world/camera/<track>/<name>/axes    Arrows3D: model x, y, z (red, green, blue)
    metrics/fps                         frames per second between distinct frames (wall clock)
    metrics/latency_ms/<track>/<stage>  the caller's stage timings [ms]
    metrics/add_mm/<track>/<name>       ADD (ADD-S for symmetric objects) against ground truth [mm]
    world/camera/image/tracker/<name>   Boxes2D: a tracked object's next crop box, labelled with its state
    metrics/tracking/<name>             1 while the object is tracked, 0 once its track is lost

A *track* is one source of poses ("pytorch", "onnx_fp32", "onnx_int8", ...; ground truth is the
track "gt"). Several tracks logged for the same frame index share the frame and its timeline
position, each in its own colour, so drift between backends shows as boxes that part. Latency
is per track too: two backends' latencies under one path would overwrite each other.

A long live stream must not exhaust the viewer's memory: frames are JPEG-encoded by default
(about 20x smaller than raw RGB), and ``max_fps`` drops frames (and their 2D overlays) above a
rate while poses and scalars are still logged for every frame.
"""

from __future__ import annotations

import re
import time
import uuid
import zlib
from collections.abc import Iterable, Mapping
from pathlib import Path

import cv2
import numpy as np

from runtime.errors import PoselectrError
from runtime.metadata import ObjectInfo
from runtime.metrics import pose_error
from viz.overlay import (
    ObjectsLike,
    PoseLike,
    axis_segments,
    box_segments,
    find_object,
    is_drawable,
    object_lookup,
    pose_label,
    pose_name,
    project_segments,
)

GT_TRACK = "gt"
# RGB. Fixed colours for the tracks the project compares; others get a stable hashed colour.
TRACK_COLOURS: dict[str, tuple[int, int, int]] = {
    GT_TRACK: (46, 204, 113),
    "estimate": (155, 89, 182),
    "pytorch": (52, 152, 219),
    "onnx_fp32": (241, 196, 15),
    "onnx_int8": (231, 76, 60),
}
_EXTRA_COLOURS = ((26, 188, 156), (230, 126, 34), (236, 64, 122), (149, 165, 166), (0, 184, 212))
AXIS_COLOURS_RGB = ((255, 0, 0), (0, 255, 0), (0, 0, 255))
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
# The SDK cuts a chunk per entity per flush tick (rerun's default 0.2 s), and a saving process
# grew with the chunks sent: ~0.6 MB/s at 0.2 s with the ~40 entities a frame logs here, ~0.1
# MB/s at 2 s (docs/RELIABILITY.md). A file has no viewer waiting, so saving batches for longer.
SAVE_FLUSH_TICK_S = 2.0
# Saving also drains the SDK's queue every flush tick, waiting for the file to have the data: the
# queue between the logging calls and the file writer is unbounded, and on a starved CPU (other
# work on the same cores) it grew by 60 MB per 1000 frames. Waiting is the backpressure that
# bounds it; a file has no viewer to keep up with. A drain that takes longer than this is left
# to finish in the background (the next one tries again) rather than stalling the pipeline.
SAVE_DRAIN_TIMEOUT_S = 5.0


class RerunModeError(PoselectrError, ValueError):
    """The Rerun sink is unusable: a mode other than spawn, save:FILE.rrd or connect[:URL], a
    save folder that does not exist, or a viewer that could not be reached."""


def parse_mode(mode: str) -> tuple[str, str | None]:
    """Split a mode string into (kind, argument).

    Args:
        mode: ``"spawn"``, ``"save:FILE.rrd"``, ``"connect"`` or ``"connect:URL"``.

    Returns:
        ("spawn", None), ("save", path) or ("connect", url or None).

    Raises:
        RerunModeError: anything else.
    """
    kind, _, arg = mode.partition(":")
    if kind == "spawn" and not arg:
        return "spawn", None
    if kind == "save" and arg:
        return "save", arg
    if kind == "connect":
        return "connect", arg or None
    raise RerunModeError(
        f"rerun mode {mode!r} is not one of 'spawn', 'save:FILE.rrd', 'connect' or 'connect:URL' "
        f"(e.g. connect:{DEFAULT_CONNECT_URL})"
    )


def track_colour(track: str) -> tuple[int, int, int]:
    """RGB colour of a track: fixed for the known tracks, stable by name for others."""
    if track in TRACK_COLOURS:
        return TRACK_COLOURS[track]
    return _EXTRA_COLOURS[zlib.crc32(track.encode()) % len(_EXTRA_COLOURS)]


def entity_name(name: str) -> str:
    """An object or track name as one entity path part (Rerun splits paths on '/')."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name) or "_"


def corner_add(obj: ObjectInfo, R: np.ndarray, t: np.ndarray, R_gt: np.ndarray,
               t_gt: np.ndarray) -> float:
    """ADD (ADD-S when the object is symmetric) over the 8 corners of the object's 3D box.

    The box corners stand in for the model's points, which the runtime does not carry. For a
    translation error this equals the mesh ADD exactly; for a rotation error it is larger than
    the mesh ADD, because corners lie farther from the origin than the average surface point.
    The metric is the evaluation's own (`runtime.metrics.pose_error`), on the corners.

    Args:
        obj: the object (its box [m] and symmetry).
        R, t: (3, 3), (3,) [m] estimated pose; R_gt, t_gt: ground truth.

    Returns:
        The error [m].
    """
    return pose_error(R, t, R_gt, t_gt, obj.corners(), obj.symmetric)


class RerunLogger:
    """Stream frames, poses and metrics to a Rerun viewer or an .rrd file.

    Uses its own `rr.RecordingStream`, never the global one, so several loggers (or a library
    that also logs) do not write into each other's recordings.

    Args:
        mode: "spawn" (start a local viewer), "save:FILE.rrd" or "connect[:URL]" (a running
            viewer or server, default ``rerun+http://127.0.0.1:9876/proxy``).
        app_id: Rerun application id (recordings of one app share viewer settings).
        max_fps: log at most this many frames per second (by wall clock); the frames skipped
            still get their poses and scalars. None logs every frame.
        jpeg_quality: JPEG quality 1-100 for the frames; None logs raw pixels (lossless, about
            20x more memory in the viewer).
        recording_id: id of the recording (default: a fresh random one).
        spawn_memory_limit: memory the spawned viewer may use before it drops the oldest data.
        blueprint: send a default layout (frame, 3D scene, metric plots).
        flush_tick_s: [s] how long the SDK batches rows before sending a chunk; None: rerun's
            default (0.2 s) for live viewers, `SAVE_FLUSH_TICK_S` when saving to a file. When
            saving, the logger also waits for the file every `flush_tick_s` (bounded memory).

    Raises:
        RerunModeError: malformed `mode`, or a save path whose folder does not exist. (With
            "connect", rerun waits up to ~5 s for the viewer here and reports an unreachable one
            when `close` flushes.)
    """

    def __init__(
        self,
        mode: str,
        app_id: str = "poselectr",
        max_fps: float | None = None,
        jpeg_quality: int | None = 75,
        *,
        recording_id: str | None = None,
        spawn_memory_limit: str = "75%",
        blueprint: bool = True,
        flush_tick_s: float | None = None,
    ) -> None:
        import rerun as rr

        if max_fps is not None and not max_fps > 0:
            raise RerunModeError(f"max_fps must be positive or None, got {max_fps}")
        if jpeg_quality is not None and not 1 <= int(jpeg_quality) <= 100:
            raise RerunModeError(f"jpeg_quality must be 1..100 or None, got {jpeg_quality}")
        kind, arg = parse_mode(mode)
        self.mode = mode
        self.max_fps = max_fps
        self.jpeg_quality = None if jpeg_quality is None else int(jpeg_quality)
        self._rr = rr
        if flush_tick_s is None and kind == "save":
            flush_tick_s = SAVE_FLUSH_TICK_S
        batcher = None if flush_tick_s is None else rr.ChunkBatcherConfig(flush_tick=flush_tick_s)
        self.rec = rr.RecordingStream(
            app_id, recording_id=recording_id or str(uuid.uuid4()), make_default=False,
            make_thread_default=False, batcher_config=batcher,
        )
        bp = self._blueprint() if blueprint else None
        if kind == "save":
            path = Path(arg)
            if path.is_dir():
                raise RerunModeError(f"cannot save the recording: {path} is a folder; give a file "
                                     f"path such as save:{path / 'poses.rrd'}")
            if not path.parent.is_dir():
                raise RerunModeError(f"cannot save the recording: folder {path.parent} does not exist")
            try:
                self.rec.save(path, default_blueprint=bp)
            except RuntimeError as e:  # permissions, a full disk: rerun's own words, one line
                raise RerunModeError(f"cannot save the recording to {path}: {str(e).splitlines()[0]}") from None
        elif kind == "spawn":
            self.rec.spawn(memory_limit=spawn_memory_limit, default_blueprint=bp)
        else:
            url = arg or DEFAULT_CONNECT_URL
            try:
                self.rec.connect_grpc(url, default_blueprint=bp)
            except RuntimeError as e:
                raise RerunModeError(f"cannot connect to the Rerun viewer at {url!r} "
                                     f"({str(e).splitlines()[0]}); pass connect:rerun+http://HOST:9876/proxy "
                                     "or connect alone for the local viewer") from None
        # Tell the 3D view that the world is a camera frame (y down), so "up" looks right.
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)

        self._frame: int | None = None
        self._image_this_frame = True
        self._image_logged_for: int | None = None
        self._last_image_time = -np.inf
        self._last_frame_time: float | None = None
        self._fps: float | None = None
        self._pinhole: tuple | None = None
        self._gt_logged_for: int | None = None
        # Entities drawn in the last logged frame per track, to clear objects that vanished;
        # without it a lost object's last pose would stay on screen (Rerun shows latest-at).
        self._live3d: dict[str, set[str]] = {}
        self._live2d: dict[str, set[str]] = {}
        self._drain_every_s = flush_tick_s if kind == "save" else None
        self._last_drain = time.perf_counter()
        self.drain_timeouts = 0
        self.closed = False

    @staticmethod
    def _blueprint():
        import rerun.blueprint as rrb

        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial2DView(origin="world/camera/image", name="frame"),
                rrb.Vertical(
                    rrb.Spatial3DView(origin="world", name="3D"),
                    rrb.TimeSeriesView(origin="metrics", name="metrics"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    # --- per frame ------------------------------------------------------------------------------

    def log_frame(
        self,
        frame_index: int,
        image_bgr: np.ndarray | None,
        K: np.ndarray,
        poses: Iterable[PoseLike],
        objects: ObjectsLike,
        timings: Mapping[str, float] | None = None,
        gt_poses: Iterable[PoseLike] | None = None,
        track: str = "estimate",
        add_mm: Mapping[str, float] | None = None,
    ) -> None:
        """Log one frame's image, camera, one track's poses and the metrics.

        Call it once per track for the same `frame_index` to compare tracks: the image, the
        camera, fps and the ground truth are logged only by the first call of a frame.

        Args:
            frame_index: position on the ``frame`` timeline.
            image_bgr: (H, W, 3) uint8 BGR frame, (H, W) grey, or None to log no image.
            K: (3, 3) camera matrix [px] of the frame.
            poses: this track's model-to-camera poses (obj_id, name, R (3, 3), t (3,) [m]);
                poses with ``valid=False`` or non-finite R/t are not drawn (as if lost).
            objects: the model's objects (ObjectInfo sequence or obj_id -> ObjectInfo).
            timings: stage name -> latency [ms] of this track, e.g. {"preprocess": 1.2}.
            gt_poses: ground-truth poses; logged as track "gt", and each estimate's ADD against
                the ground-truth pose of the same object (nearest one if several) is logged.
            track: name of this pose source; its colour comes from `track_colour`.
            add_mm: object name -> ADD [mm] computed by the caller (e.g. over the mesh points);
                these replace the box-corner ADD (`corner_add`) computed here otherwise.

        Raises:
            ValueError: a pose's obj_id is not among `objects`.
        """
        rr = self._rr
        if self.closed:
            raise RuntimeError("RerunLogger.log_frame after close()")
        lookup = object_lookup(objects)
        poses = list(poses)
        gt = None if gt_poses is None else list(gt_poses)
        self.rec.set_time("frame", sequence=int(frame_index))
        if frame_index != self._frame:
            self._start_frame(int(frame_index))

        height = width = None
        if image_bgr is not None:
            height, width = image_bgr.shape[:2]
            if self._image_this_frame and self._image_logged_for != frame_index:
                self._log_image(image_bgr)
                self._image_logged_for = int(frame_index)
        draw2d = image_bgr is not None and self._image_this_frame
        self._log_pinhole(K, width, height)

        if gt is not None and track != GT_TRACK and self._gt_logged_for != frame_index:
            self._log_track(GT_TRACK, gt, K, lookup, draw2d)
            self._gt_logged_for = int(frame_index)
        names = self._log_track(track, poses, K, lookup, draw2d)
        if track == GT_TRACK:
            self._gt_logged_for = int(frame_index)

        for stage, ms in (timings or {}).items():
            self.rec.log(
                f"metrics/latency_ms/{entity_name(track)}/{entity_name(stage)}",
                rr.Scalars(float(ms)),
            )
        if track != GT_TRACK:
            errors = {} if gt is None else self._corner_adds(poses, names, gt, lookup)
            errors.update({entity_name(k): float(v) for k, v in (add_mm or {}).items()})
            for name, mm in errors.items():
                self.rec.log(f"metrics/add_mm/{entity_name(track)}/{name}", rr.Scalars(mm))

    def _start_frame(self, frame_index: int) -> None:
        now = time.perf_counter()
        if self._last_frame_time is not None:
            dt = now - self._last_frame_time
            if dt > 0:
                # Smoothed, so a single slow frame (GC, disk) does not make the plot jump.
                self._fps = 1.0 / dt if self._fps is None else 0.8 * self._fps + 0.2 / dt
                self.rec.log("metrics/fps", self._rr.Scalars(self._fps))
        self._last_frame_time = now
        self._frame = frame_index
        if self._drain_every_s is not None and now - self._last_drain >= self._drain_every_s:
            self._drain()
            self._last_drain = time.perf_counter()
        if self.max_fps is None or now - self._last_image_time >= 1.0 / self.max_fps:
            self._image_this_frame = True
            self._last_image_time = now
        else:
            self._image_this_frame = False

    def _log_image(self, image_bgr: np.ndarray) -> None:
        rr = self._rr
        img = np.ascontiguousarray(image_bgr)
        if self.jpeg_quality is not None:
            # cv2 encodes BGR (and grey) input correctly, so no colour conversion is needed.
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ValueError(f"JPEG encoding failed for an image of shape {img.shape}")
            self.rec.log("world/camera/image", rr.EncodedImage(contents=buf.tobytes(),
                                                               media_type="image/jpeg"))
        elif img.ndim == 2:
            self.rec.log("world/camera/image", rr.Image(img, color_model="L"))
        else:
            self.rec.log("world/camera/image", rr.Image(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))

    def _log_pinhole(self, K: np.ndarray, width: int | None, height: int | None) -> None:
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        if width is None:
            if self._pinhole is None:
                raise ValueError("the first frame needs an image: the camera's size comes from it")
            width, height = self._pinhole[1], self._pinhole[2]
        key = (tuple(K.ravel()), width, height)
        if key == self._pinhole:
            return  # latest-at: the camera logged earlier still holds
        self._pinhole = key
        self.rec.log(
            "world/camera/image",
            self._rr.Pinhole(image_from_camera=K, width=width, height=height,
                             camera_xyz=self._rr.ViewCoordinates.RDF),
        )

    def _log_track(
        self,
        track: str,
        poses: list[PoseLike],
        K: np.ndarray,
        lookup: Mapping[int, ObjectInfo],
        draw2d: bool,
    ) -> list[str]:
        """Log one track's poses; returns the entity name used for each pose ("" if skipped)."""
        rr = self._rr
        colour = track_colour(track)
        tname = entity_name(track)
        names: list[str] = []
        seen: dict[str, int] = {}
        now3d: set[str] = set()
        now2d: set[str] = set()
        for pose in poses:
            obj = find_object(lookup, pose)
            if not is_drawable(pose):
                names.append("")  # not a pose: nothing to draw or score; it reads as lost
                continue
            base = entity_name(pose_name(pose, obj))
            # Two instances of one object in a frame need two entities.
            seen[base] = seen.get(base, 0) + 1
            name = base if seen[base] == 1 else f"{base}_{seen[base]}"
            names.append(name)
            R = np.asarray(pose.R, dtype=np.float64).reshape(3, 3)
            t = np.asarray(pose.t, dtype=np.float64).reshape(3)
            path3d = f"world/camera/{tname}/{name}"
            size = np.asarray(obj.bbox_size, dtype=np.float64)
            centre = np.asarray(obj.bbox_min, dtype=np.float64) + 0.5 * size
            self.rec.log(path3d, rr.Transform3D(translation=t, mat3x3=R))
            self.rec.log(path3d, rr.Boxes3D(half_sizes=[0.5 * size], centers=[centre],
                                            colors=[colour], labels=[f"{track}: {pose_label(pose, obj)}"]))
            _, ends = axis_segments(obj)
            self.rec.log(f"{path3d}/axes", rr.Arrows3D(vectors=ends, colors=AXIS_COLOURS_RGB))
            now3d.add(path3d)
            if draw2d:
                uv, vis = project_segments(*box_segments(obj), R, t, K)
                path2d = f"world/camera/image/{tname}/{name}"
                strips = [seg for seg, v in zip(uv, vis) if v]
                self.rec.log(path2d, rr.LineStrips2D(strips, colors=[colour],
                                                     labels=[f"{track}: {pose_label(pose, obj)}"]))
                now2d.add(path2d)
        # flat clears of each entity drawn (Rerun deprecates recursive ones)
        for path in self._live3d.get(track, set()) - now3d:
            self.rec.log(path, rr.Clear(recursive=False))
            self.rec.log(f"{path}/axes", rr.Clear(recursive=False))
        self._live3d[track] = now3d
        if draw2d:
            for path in self._live2d.get(track, set()) - now2d:
                self.rec.log(path, rr.Clear(recursive=False))
            self._live2d[track] = now2d
        return names

    def log_tracker(self, frame_index: int, states: Iterable[Mapping], objects: ObjectsLike) -> None:
        """Log the tracker's state (`runtime.tracking.PoseTracker.states`): each track's box for
        the next frame on the image, labelled ``name: state`` (and why it was lost), and a 0/1
        scalar per object. Boxes of lost tracks are cleared."""
        rr = self._rr
        lookup = object_lookup(objects)
        self.rec.set_time("frame", sequence=int(frame_index))
        for st in states:
            obj = lookup.get(int(st["obj_id"]))
            name = entity_name(obj.name if obj is not None else str(st["obj_id"]))
            alive = st["state"] != "lost"
            self.rec.log(f"metrics/tracking/{name}", rr.Scalars(1.0 if alive else 0.0))
            path = f"world/camera/image/tracker/{name}"
            if alive:
                label = f"{name}: {st['state']}"
                self.rec.log(path, rr.Boxes2D(array=[st["box"]], array_format=rr.Box2DFormat.XYWH,
                                              labels=[label], colors=[track_colour("tracker")]))
            else:
                self.rec.log(path, rr.Clear(recursive=False))

    @staticmethod
    def _corner_adds(
        poses: list[PoseLike], names: list[str], gt: list[PoseLike], lookup: Mapping[int, ObjectInfo]
    ) -> dict[str, float]:
        out: dict[str, float] = {}
        for pose, name in zip(poses, names):
            if not name:
                continue  # an invalid pose has no error to plot (the runtime reports why)
            cands = [g for g in gt if int(g.obj_id) == int(pose.obj_id) and is_drawable(g)]
            if not cands:
                continue  # a detection without ground truth has no error to plot
            t = np.asarray(pose.t, dtype=np.float64).reshape(3)
            g = min(cands, key=lambda g: float(np.linalg.norm(np.asarray(g.t).reshape(3) - t)))
            obj = find_object(lookup, pose)
            out[name] = 1000.0 * corner_add(obj, pose.R, t, g.R, g.t)
        return out

    def _drain(self) -> None:
        """Wait until what was logged so far is in the file (see SAVE_DRAIN_TIMEOUT_S)."""
        try:
            self.rec.flush(timeout_sec=SAVE_DRAIN_TIMEOUT_S)
        except Exception:  # rerun's timeout error has no public class; close() flushes in full
            self.drain_timeouts += 1

    # --- lifetime -------------------------------------------------------------------------------

    def close(self) -> None:
        """Flush everything to the sink and end the recording (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            # Bounded: a viewer that went away must not hang the pipeline's shutdown forever.
            self.rec.flush(timeout_sec=30.0)
        except RuntimeError as e:  # raised by rerun when the gRPC sink never connected
            raise RerunModeError(
                f"the recording could not be delivered ({self.mode}): {e}; start a viewer with "
                "`rerun` first, or record to a file with save:FILE.rrd"
            ) from None
        finally:
            self.rec.disconnect()

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
