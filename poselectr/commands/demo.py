"""`poselectr demo`: the shipped int8 edge model on a rendered moving scene, no camera needed.

Frames come from `SyntheticSource` (OpenGL, with ground truth); boxes are the visible pixels a
detector would box, every frame, or with ``--track`` on the first frame only (then each box
follows its object's pose, `runtime.tracking`); the torch-free runtime (`PosePipeline`)
estimates the poses; each pose is
scored against the ground truth (ADD, or ADD-S for symmetric objects, over the mesh) and
everything is logged to Rerun (`demo.rrd`, or a spawned viewer).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from runtime.arg_types import TRACK_SIZES, add_precision, add_test_time_crops

HELP = "run the shipped edge int8 model on a synthetic moving scene; print poses and ADD; save demo.rrd"

ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_MODEL = ASSETS / "edge.int8.onnx"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="exported .onnx (default: "
                   "the shipped edge int8 model)")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--objects", type=int, default=3, help="objects in the scene")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime",
                   help="inference engine for the .onnx files (openvino: pip install openvino)")
    add_precision(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rrd", type=Path, default=Path("demo.rrd"), help="Rerun recording to save")
    p.add_argument("--spawn", action="store_true", help="spawn the Rerun viewer instead of saving")
    p.add_argument("--no-rerun", action="store_true", help="log nothing to Rerun")
    p.add_argument("--overlay", type=Path, help="save a PNG strip of a few frames with poses drawn")
    p.add_argument("--track", action="store_true",
                   help="boxes from the first frame only; later ones follow the poses "
                        "(runtime.tracking); lost objects count as misses")
    p.add_argument("--track-appearance", type=float, default=0.0, metavar="D",
                   help="with --track: drop a track whose box stops looking like its object "
                        "(colour-signature distance above D, 0..1; 0: no check)")
    p.add_argument("--track-size", choices=TRACK_SIZES, default=TRACK_SIZES[0],
                   help="with --track: how a pose sizes the next box (runtime.tracking.TrackerConfig)")
    add_test_time_crops(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no per-frame lines")


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from poselectr.synth.moving_scene import SyntheticSource
    from poselectr.synth.objects import builtin_objects
    from runtime.errors import PoselectrError
    from runtime.metrics import pose_error
    from runtime.output_paths import check_output_file
    from runtime.pipeline import PosePipeline
    from runtime.postprocess import Pose
    from runtime.session import open_session

    if not args.model.is_file():
        raise PoselectrError(f"model {args.model} not found; pass --model, or export one with "
                             "`poselectr export` (the shipped model lives in poselectr/assets/)")
    if args.frames < 1 or args.objects < 1:
        raise PoselectrError(f"--frames and --objects take counts >= 1 (got {args.frames} and "
                             f"{args.objects})")
    if args.overlay is not None:  # checked now: it is written after the whole run
        check_output_file(args.overlay, "--overlay", (".png", ".jpg", ".jpeg"))
    session = open_session(args.model, args.backend, threads=args.threads, precision=args.precision)
    meta = session.metadata
    by_name = {o.name: o for o in builtin_objects()}
    known = [o for o in meta.objects if o.name in by_name][: args.objects]
    if not known:
        raise PoselectrError(f"{args.model} knows none of the built-in synthetic objects "
                             f"({', '.join(by_name)}); the demo needs a model trained on them")
    meshes = [by_name[o.name] for o in known]
    rng = np.random.default_rng(0)
    points = {o.obj_id: m.vertices[rng.choice(len(m.vertices), min(1000, len(m.vertices)),
                                              replace=False)].astype(np.float64)
              for o, m in zip(known, meshes)}
    info = {o.obj_id: o for o in known}
    source = SyntheticSource(meshes, obj_ids=[o.obj_id for o in known], frames=args.frames,
                             seed=args.seed)
    pipeline = PosePipeline(session, test_time_crops=args.test_time_crops)
    tracker = None
    if args.track:
        from runtime.tracking import PoseTracker, TrackerConfig

        tracker = PoseTracker(meta.objects, TrackerConfig(max_appearance=args.track_appearance,
                                                          size=args.track_size))
    logger = None
    if not args.no_rerun:
        from viz.rerun_log import RerunLogger

        logger = RerunLogger("spawn" if args.spawn else f"save:{args.rrd}", app_id="poselectr-demo")
    compute = getattr(session, "precision", "fp32")  # OpenVINO's --precision bf16 runs a file's floats in bf16
    precision = meta.precision if compute == "fp32" else f"{meta.precision} file in {compute}"
    print(f"demo: {args.model.name} ({precision}, {meta.preset}/{meta.variant}), "
          f"{len(known)} objects, {args.frames} frames, {args.threads} threads")
    errors: list[tuple[float, float]] = []  # (error [m], diameter [m])
    overlay_frames = []
    t0 = time.perf_counter()
    log_ms = []
    try:
        for frame in source:
            visible = source.boxes_for(frame)
            if tracker is None:
                poses = pipeline.process(frame, visible)
            else:
                poses = pipeline.process(frame, tracker.boxes(visible if frame.index == 0 else []))
                tracker.update(poses, pipeline.last_K, *pipeline.last_size,
                               image=pipeline.last_image if tracker.needs_image else None)
                # scored like the per-frame boxes: every visible object once, a lost one a miss
                seen = {p.obj_id for p in poses}
                missed = [obj_id for obj_id, _ in visible if obj_id not in seen]
                shown = {obj_id for obj_id, _ in visible}
                poses = [p for p in poses if p.obj_id in shown]
                errors.extend((np.inf, info[obj_id].diameter) for obj_id in missed)
            gt = {g.obj_id: g for g in frame.gt}
            add_mm, parts = {}, []
            if tracker is not None:
                parts += [f"{info[i].name}: lost" for i in missed]
            for p in poses:
                g = gt[p.obj_id]
                o = info[p.obj_id]
                if not p.valid:
                    errors.append((np.inf, o.diameter))
                    parts.append(f"{o.name}: invalid ({p.reason})")
                    continue
                e = pose_error(p.R, p.t, g.R, g.t, points[p.obj_id], o.symmetric)
                errors.append((e, o.diameter))
                add_mm[o.name] = e * 1000.0
                parts.append(f"{o.name}: t=({p.t[0]:+.3f},{p.t[1]:+.3f},{p.t[2]:.3f}) m "
                             f"{'ADD-S' if o.symmetric else 'ADD'} {e * 1000:.1f} mm")
            if not args.quiet:
                print(f"frame {frame.index:4d}  " + "  ".join(parts))
            if logger is not None:
                start = time.perf_counter()
                gts = [Pose(obj_id=g.obj_id, name=info[g.obj_id].name, R=g.R, t=g.t, box=None,
                            crop=(0.0, 0.0, 0.0)) for g in frame.gt]
                logger.log_frame(frame.index, frame.image, frame.K, [p for p in poses if p.valid],
                                 list(meta.objects), pipeline.last_timings.as_dict(),
                                 gt_poses=gts, add_mm=add_mm,
                                 track=f"onnx_{meta.precision}" + ("" if compute == "fp32" else f"_{compute}"))
                if tracker is not None:
                    logger.log_tracker(frame.index, tracker.states(), list(meta.objects))
                log_ms.append((time.perf_counter() - start) * 1000.0)
            if args.overlay and frame.index % max(args.frames // 4, 1) == 0 and len(overlay_frames) < 4:
                from viz.overlay import draw_poses

                img = draw_poses(frame.image, [p for p in poses if p.valid], frame.K, list(meta.objects))
                overlay_frames.append(img)
    finally:
        source.close()
        if logger is not None:
            logger.close()
    elapsed = time.perf_counter() - t0
    e = np.array(errors).reshape(-1, 2)
    acc = 100.0 * float(np.mean(e[:, 0] <= 0.1 * e[:, 1])) if len(e) else float("nan")
    finite = e[np.isfinite(e[:, 0]), 0]
    print(f"\nmean ADD(-S) {finite.mean() * 1000:.1f} mm; ADD(-S) 0.1d accuracy {acc:.1f}% over "
          f"{len(e)} poses")
    print(pipeline.stats.summary())
    if tracker is not None:
        lost = [t for t in tracker.tracks.values() if not t.alive]
        why = "; ".join(f"{info[t.obj_id].name}: {t.reason}" for t in lost)
        print(f"tracking: {len(tracker.tracks) - len(lost)} of {len(tracker.tracks)} tracks alive "
              f"at the end{'; lost ' + why if lost else ''}")
    if log_ms:
        print(f"rerun logging {np.mean(log_ms):.2f} ms/frame; wall clock "
              f"{len(log_ms) / elapsed:.1f} FPS including rendering and logging")
    if logger is not None and not args.spawn:
        print(f"saved {args.rrd} (open it with: rerun {args.rrd})")
    if overlay_frames:
        import cv2

        from runtime.model_file import atomic_write_bytes

        ok, data = cv2.imencode(args.overlay.suffix.lower(), np.concatenate(overlay_frames, axis=1))
        if not ok:
            raise PoselectrError(f"--overlay: OpenCV could not encode {args.overlay.suffix} images")
        atomic_write_bytes(args.overlay, lambda f: f.write(data.tobytes()))
        print(f"saved {args.overlay}")
    return 0 if len(e) else 1


