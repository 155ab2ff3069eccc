"""`poselectr run`: estimate poses on a camera, video, image folder or stream with an exported model.

Only the standard library (and runtime.arg_types, which imports nothing else) is imported at module
level, so that `poselectr --help` stays fast; `viz` (rerun, overlays) is imported only for
--rerun/--show/--save-video.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from runtime.arg_types import TRACK_SIZES, add_precision, add_test_time_crops, positive_seconds

HELP = "run an exported .onnx model on a camera, video, image folder or stream"

VIZ_HINT = "pip install poselectr[viz]"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="exported .onnx model")
    parser.add_argument(
        "--source", required=True,
        help="camera index (0), video file, image folder, image file, or stream URL (rtsp://, http://)",
    )
    parser.add_argument(
        "--intrinsics",
        help="camera calibration: OpenCV YAML, ROS camera_info YAML or BOP scene_camera.json/camera.json",
    )
    boxes = parser.add_mutually_exclusive_group()
    boxes.add_argument(
        "--boxes", metavar="FILE",
        help='JSON {"<frame>"|"*": [{"obj_id": ID, "bbox": [x, y, w, h]}, ...]} (pixels)',
    )
    boxes.add_argument(
        "--box", action="append", default=[], metavar="OBJ_ID,x,y,w,h",
        help="a box for every frame (repeatable); with no boxes the whole frame is one crop",
    )
    parser.add_argument(
        "--track", action=argparse.BooleanOptionalAction, default=None,
        help="follow each object from its pose: a box starts a track, later frames crop where the "
             "last pose puts the object, and a lost track restarts from the next box given; "
             "boxes-file entries for a frame re-anchor tracks, --box and \"*\" only start them "
             "(default: on when boxes are given)",
    )
    parser.add_argument(
        "--track-appearance", type=float, default=0.0, metavar="D",
        help="drop a track whose box centre stops looking like the object it started on: D is the "
             "largest colour-signature distance allowed (Hellinger, 0..1; e.g. 0.5); 0 (default): no "
             "check. For one tracked object in clutter, where no second track can overlap it",
    )
    parser.add_argument(
        "--track-size", choices=TRACK_SIZES, default=TRACK_SIZES[0],
        help="how a pose sizes the next box: depth (default: the diameter at the pose's depth) or "
             "pose (the box of its outline at the pose); see runtime.tracking.TrackerConfig",
    )
    parser.add_argument("--threads", type=int, default=2, help="inference threads (0: one per core)")
    parser.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime",
                        help="inference engine for the .onnx file (openvino: pip install openvino)")
    add_precision(parser)
    parser.add_argument(
        "--providers", default="CPUExecutionProvider",
        help="onnxruntime execution providers, comma-separated, in priority order",
    )
    parser.add_argument(
        "--optimization", default="all", choices=["disable", "basic", "extended", "all"],
        help="onnxruntime graph optimization level",
    )
    parser.add_argument("--no-undistort", action="store_true", help="frames are already rectified")
    add_test_time_crops(parser)
    parser.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    parser.add_argument("--json-out", metavar="FILE", help="write one JSON line per frame ('-': stdout)")
    parser.add_argument(
        "--rerun", metavar="MODE", help="log to rerun: spawn | save:FILE.rrd | connect[:URL]"
    )
    parser.add_argument("--show", action="store_true", help="show frames with poses drawn (needs a GUI OpenCV)")
    parser.add_argument("--save-video", metavar="FILE", help="write frames with poses drawn (.mp4 or .avi)")
    parser.add_argument(
        "--read-timeout", type=positive_seconds, default=5.0, metavar="S",
        help="seconds without a frame before a camera/stream counts as stalled",
    )
    parser.add_argument(
        "--reconnects", type=int, default=3, help="reconnection attempts for cameras and streams"
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="print only the summary")


def _missing_viz(e: ModuleNotFoundError, flag: str) -> Exception | None:
    """The install hint for a missing viz module or rerun-sdk; None for any other module."""
    from runtime.errors import PoselectrError

    missing = e.name or ""
    if missing == "viz" or missing.startswith("viz.") or missing.split(".")[0] == "rerun":
        return PoselectrError(
            f"{flag} needs the visualization extra ({missing} is not installed): {VIZ_HINT}"
        )
    return None


def _import_viz(module: str, flag: str) -> Any:
    """Import a viz module for `flag`, or explain which extra to install."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        err = _missing_viz(e, flag)
        if err is None:
            raise
        raise err from None


def _rerun_logger(mode: str) -> Any:
    """viz's RerunLogger for `mode`; it imports rerun when constructed, hence the wrapping."""
    cls = _import_viz("viz.rerun_log", "--rerun").RerunLogger
    try:
        # RerunLogger checks the mode string itself (spawn | save:FILE.rrd | connect[:URL])
        return cls(mode)
    except ModuleNotFoundError as e:
        err = _missing_viz(e, "--rerun")
        if err is None:
            raise
        raise err from None


def _format_pose(pose) -> str:
    import numpy as np

    label = f"obj {pose.obj_id}" + (f" ({pose.name})" if pose.name else "")
    if not pose.valid:
        return f"  {label}: INVALID ({pose.reason})"
    t = np.array2string(pose.t, precision=4, sign=" ", floatmode="fixed")
    R = np.array2string(pose.R, precision=4, sign=" ", floatmode="fixed", separator=" ")
    R = " ".join(R.split())
    return f"  {label}: t = {t} m, R = {R}"


class _VideoSink:
    """Frames with poses drawn, written to a video file opened at the first frame's size."""

    def __init__(self, path: str, fps: float | None) -> None:
        self.path, self.fps, self.writer = path, fps or 30.0, None

    def write(self, image) -> None:
        import cv2

        from runtime.errors import PoselectrError

        if self.writer is None:
            fourcc = "MJPG" if self.path.lower().endswith(".avi") else "mp4v"
            h, w = image.shape[:2]
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self.writer = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*fourcc), self.fps, (w, h))
            if not self.writer.isOpened():
                raise PoselectrError(f"--save-video: cannot write {self.path} (use .mp4 or .avi)")
        self.writer.write(image)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def run(args: argparse.Namespace) -> int:
    import logging

    from runtime.boxes import BoxSchedule
    from runtime.errors import PoselectrError
    from runtime.intrinsics import CameraIntrinsics, ImageSizeUnknownError
    from runtime.pipeline import STAGES, PosePipeline
    from runtime.session import open_session
    from runtime.sources import open_source

    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=logging.WARNING if args.quiet else logging.INFO,
            format="%(levelname)s: %(message)s",
            stream=sys.stderr,
        )
    if args.max_frames is not None and args.max_frames <= 0:
        raise PoselectrError(f"--max-frames must be positive, got {args.max_frames}")

    if args.backend == "onnxruntime":
        session = open_session(
            args.model,
            threads=args.threads,
            precision=args.precision,
            providers=[p.strip() for p in args.providers.split(",") if p.strip()],
            optimization=args.optimization,
        )
    else:
        session = open_session(args.model, args.backend, threads=args.threads, precision=args.precision)
    session.warmup()  # so the first frame's timings measure the model, not its first run
    meta = session.metadata
    if args.track and not (args.boxes or args.box):
        raise PoselectrError("--track needs a box to start from: pass --box OBJ_ID,x,y,w,h or "
                             "--boxes FILE (an entry for the first frame is enough)")
    if args.boxes:
        schedule: BoxSchedule | None = BoxSchedule.load(args.boxes)
    elif args.box:
        schedule = BoxSchedule.from_args(args.box)
    else:
        schedule = None
        if len(meta.objects) != 1:
            ids = ", ".join(str(o.obj_id) for o in meta.objects)
            raise PoselectrError(
                f"{args.model} knows {len(meta.objects)} objects ({ids}); say which is where with "
                "--boxes FILE or --box OBJ_ID,x,y,w,h"
            )
    if schedule is not None:
        for obj_id in sorted(schedule.obj_ids):
            meta.object_index(obj_id)  # fail before opening the camera, not at frame 1000
    if not args.intrinsics:
        # cameras, videos, folders and streams carry no camera matrix, and a pose needs one:
        # say so before the camera opens, not at its first frame
        raise PoselectrError("no camera intrinsics: pass --intrinsics FILE (OpenCV YAML, ROS "
                             "camera_info YAML or BOP camera.json; `poselectr calibrate` writes one "
                             "from checkerboard photos)")
    tracker = None
    if schedule is not None and args.track is not False:
        from runtime.tracking import PoseTracker, TrackerConfig

        tracker = PoseTracker(meta.objects, TrackerConfig(max_appearance=args.track_appearance,
                                                          size=args.track_size))

    intrinsics = None
    if args.intrinsics:
        try:
            intrinsics = CameraIntrinsics.load(args.intrinsics)
        except ImageSizeUnknownError:
            pass  # BOP scene_camera.json: the first frame tells the size (checked there)

    if args.save_video:  # before the camera opens: a bad path found after the run loses it
        from runtime.output_paths import check_output_file

        check_output_file(args.save_video, "--save-video", (".mp4", ".avi"))
    # viz is optional: import it (and fail with the install hint) before any frame is read
    draw = None
    if args.show or args.save_video:
        draw = _import_viz("viz.overlay", "--show/--save-video").draw_poses
    logger = None

    json_to_stdout = args.json_out == "-"
    printing = not args.quiet and not json_to_stdout
    pipeline: PosePipeline | None = None
    with contextlib.ExitStack() as stack:
        if args.rerun:
            logger = _rerun_logger(args.rerun)
            stack.callback(logger.close)
        source = stack.enter_context(
            open_source(args.source, read_timeout=args.read_timeout, reconnects=args.reconnects)
        )
        out = None
        if args.json_out:
            try:
                # line-buffered: a run that is killed leaves whole lines, and `tail -f` sees each
                out = sys.stdout if json_to_stdout else stack.enter_context(
                    open(args.json_out, "w", encoding="utf-8", buffering=1)
                )
            except OSError as e:
                raise PoselectrError(
                    f"--json-out: cannot write {args.json_out} ({e.strerror}); pass a file in an "
                    "existing folder, or '-' for stdout"
                ) from None
        video = _VideoSink(args.save_video, source.fps) if args.save_video else None
        if video is not None:
            stack.callback(video.close)
        if args.show:
            stack.callback(_close_windows)
        # the summary also after an error or Ctrl-C: the frames so far were measured
        started = time.perf_counter()
        # (not for an error before the first frame: a line of zeros would only bury the error)
        stack.callback(lambda: pipeline and pipeline.stats.frames
                       and _summary(pipeline.stats, time.perf_counter() - started))

        for frame in source:
            if pipeline is None:
                if args.intrinsics and intrinsics is None:
                    h, w = frame.image.shape[:2]
                    intrinsics = CameraIntrinsics.load(args.intrinsics, image_size=(w, h))
                pipeline = PosePipeline(session, intrinsics, undistort=not args.no_undistort,
                                        test_time_crops=args.test_time_crops)
            boxes = schedule.for_frame(frame.index) if schedule is not None else None
            try:
                if tracker is not None:
                    # a boxes-file entry for this very frame is a fresh detection: it re-anchors
                    boxes = tracker.boxes(boxes, override=frame.index in schedule.per_frame)
                poses = pipeline.process(frame, boxes)
            except PoselectrError as e:
                raise PoselectrError(f"frame {frame.index}: {e}") from None
            lost = []
            if tracker is not None:
                lost = tracker.update(poses, pipeline.last_K, *pipeline.last_size,
                                      image=pipeline.last_image if tracker.needs_image else None)
            timings = pipeline.last_timings
            if out is not None:
                record = {
                    "frame": frame.index,
                    "timestamp": round(frame.timestamp, 6),
                    "poses": [p.to_dict() for p in poses],
                    "timings_ms": timings.as_dict(),
                }
                if frame.path:
                    record["path"] = frame.path
                if tracker is not None:
                    record["tracks"] = tracker.states()
                out.write(json.dumps(record) + "\n")
            if printing:
                print(
                    f"frame {frame.index}: {len(poses)} pose(s) (preprocess {timings.preprocess:.2f}, "
                    f"inference {timings.inference:.2f}, postprocess {timings.postprocess:.2f} ms)"
                )
                for p in poses:
                    print(_format_pose(p))
                for tr in lost:
                    print(f"  obj {tr.obj_id}: track lost ({tr.reason}); the next box given restarts it")
            # invalid poses have NaN R, t: reported above, never drawn as if they were poses
            valid = [p for p in poses if p.valid]
            if logger is not None:
                logger.log_frame(
                    frame.index, pipeline.last_image, pipeline.last_K, valid, meta.objects,
                    {s: getattr(timings, s) for s in STAGES},
                    gt_poses=_gt_poses(frame, meta) if frame.gt else None,
                )
                if tracker is not None:
                    logger.log_tracker(frame.index, tracker.states(), meta.objects)
            if draw is not None:
                drawn = draw(pipeline.last_image, valid, pipeline.last_K, meta.objects)
                if video is not None:
                    video.write(drawn)
                if args.show and _show(drawn):
                    break
            if args.max_frames is not None and pipeline.stats.frames >= args.max_frames:
                break
        if pipeline is None:
            skipped = getattr(source, "skipped_corrupt", None)
            why = f" ({len(skipped)} image(s) could not be decoded)" if skipped else ""
            raise PoselectrError(
                f"source {args.source} gave no frames{why}; check that it holds images or video "
                "that OpenCV can decode"
            )
    return 0


def _summary(stats, elapsed_s: float) -> None:
    # wall-clock rate too: it includes printing, JSON, drawing and logging, which stages do not
    wall = f"; {stats.frames / elapsed_s:.1f} FPS wall clock" if elapsed_s > 0 else ""
    print(f"{stats.summary()}{wall}", file=sys.stderr)


def _gt_poses(frame, meta) -> list:
    """A synthetic source's ground truth as `Pose`s (viz wants obj_id, name, R, t)."""
    from runtime.postprocess import Pose

    names = {o.obj_id: o.name for o in meta.objects}
    return [
        Pose(obj_id=g.obj_id, name=names.get(g.obj_id, str(g.obj_id)), R=g.R, t=g.t, box=None,
             crop=(0.0, 0.0, 0.0))
        for g in frame.gt
    ]


def _close_windows() -> None:
    import cv2

    try:
        cv2.destroyAllWindows()
    except cv2.error:
        pass  # headless OpenCV: there were no windows (and _show already said why)


def _show(image) -> bool:
    """Show a frame; True when the user asked to quit (q or Esc)."""
    import cv2

    from runtime.errors import PoselectrError

    try:
        cv2.imshow("poselectr", image)
        key = cv2.waitKey(1) & 0xFF
    except cv2.error:
        raise PoselectrError(
            "--show needs OpenCV with GUI support (pip install opencv-python in place of "
            "opencv-python-headless); --save-video or --rerun work without one"
        ) from None
    return key in (27, ord("q"))
