"""Soak test: N frames through the runtime with Rerun recording on, memory sampled all along.

    python -m benchmarks.soak [--frames 10000] [--model M.onnx] [--warmup 500]
        [--max-growth-mb 50] [--max-fps 10] [--jpeg-quality 75] [--rrd FILE.rrd]
        [--sample-every 100] [--threads 2] [--seed 0] [--json OUT.json] [--flush-tick S]
        [--no-rerun]

Frames come from `SyntheticSource` (a rendered moving scene with ground truth, 640x480), the
boxes from its visible pixels, the poses from `PosePipeline` on an exported model, and every
frame goes to `viz.rerun_log.RerunLogger("save:...")` with JPEG images at most `--max-fps` per
second (poses, scalars and ADD for every frame) - the configuration a long live run uses.

The model is `--model`, or else a random-weight edge model of the built-in objects block, can
and cone exported to ONNX here (its poses are nonsense; memory and the code path are what is
measured).

RSS (resident set size, /proc/self/statm) is sampled every `--sample-every` frames. Prints a
table: RSS at the start (model loaded, nothing run), after `--warmup` frames (arenas, caches and
the recording's first batches allocated), and at the end; the growth after warm-up and its
least-squares slope per 1000 frames. Exits 1 when the growth after warm-up exceeds
`--max-growth-mb`, 2 on bad arguments, else 0.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]  # the repository root, where `-m benchmarks.soak` runs

BUILTIN_NAMES = ("block", "can", "cone")


def rss_mb() -> float:
    """Current resident set size [MB] of this process."""
    try:
        with open("/proc/self/statm") as f:
            resident = int(f.read().split()[1])
        return resident * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        import psutil  # not Linux: psutil, where installed

        return psutil.Process().memory_info().rss / 1e6


@dataclass
class Verdict:
    frames: int
    rss_start_mb: float
    rss_warm_mb: float
    rss_end_mb: float
    rss_peak_mb: float
    growth_mb: float  # end - after warm-up
    slope_mb_per_1000: float  # least squares over the samples after warm-up
    bound_mb: float
    ok: bool


def analyse(samples: list[tuple[int, float]], warmup: int, bound_mb: float,
            rss_start: float) -> Verdict:
    """Judge (frame, RSS [MB]) samples: growth after the warm-up frame, and its slope.

    Args:
        samples: (frames done, RSS [MB]) in order; the first at or after `warmup` is the
            baseline.
        warmup: frames whose allocations are not counted as growth.
        bound_mb: largest growth after warm-up that passes.
        rss_start: RSS [MB] before the first frame.
    """
    if not samples:
        raise ValueError("no RSS samples")
    after = [(n, r) for n, r in samples if n >= warmup] or samples[-1:]
    base, end = after[0][1], samples[-1][1]
    slope = 0.0
    if len(after) >= 3:
        n = [float(a) for a, _ in after]
        r = [b for _, b in after]
        mn, mr = sum(n) / len(n), sum(r) / len(r)
        var = sum((x - mn) ** 2 for x in n)
        slope = 1000.0 * sum((x - mn) * (y - mr) for x, y in zip(n, r)) / var if var else 0.0
    growth = end - base
    return Verdict(frames=samples[-1][0], rss_start_mb=rss_start, rss_warm_mb=base, rss_end_mb=end,
                   rss_peak_mb=max(r for _, r in samples), growth_mb=growth,
                   slope_mb_per_1000=slope, bound_mb=bound_mb, ok=growth <= bound_mb)


def builtin_object_infos(names=BUILTIN_NAMES):
    """Runtime ObjectInfo (metres) of built-in synthetic objects, ids 1.. in the given order."""
    import numpy as np

    from poselectr.synth.objects import builtin_objects, mesh_diameter
    from runtime.metadata import ObjectInfo

    out = []
    for i, m in enumerate(builtin_objects(list(names))):
        v = m.vertices.astype(np.float64)
        lo, hi = v.min(axis=0), v.max(axis=0)
        out.append(ObjectInfo(obj_id=i + 1, name=m.name, diameter=float(mesh_diameter(v)),
                              symmetric=bool(m.symmetries_continuous or m.symmetries_discrete),
                              bbox_min=tuple(float(x) for x in lo),
                              bbox_size=tuple(float(x) for x in hi - lo)))
    return tuple(out)


def export_random_edge_model(path: Path, seed: int = 0) -> Path:
    """A random-weight edge model of block, can and cone, exported with its metadata."""
    import torch

    from export.onnx_export import export_onnx
    from poselectr.checkpoint import model_metadata
    from poselectr.config import make_config
    from poselectr.models import build_model

    objects = builtin_object_infos()
    cfg = make_config("edge", num_objects=len(objects))
    torch.manual_seed(seed)
    model = build_model(cfg.model).eval()
    meta = replace(model_metadata(cfg, objects), version="soak-random-weights")
    export_onnx(model, meta, path, dynamic_batch=True)
    return path


def soak(args: argparse.Namespace) -> tuple[Verdict, dict]:
    import numpy as np

    from poselectr.synth.moving_scene import SyntheticSource
    from poselectr.synth.objects import BUILTIN, builtin_objects
    from runtime.errors import PoselectrError
    from runtime.pipeline import PosePipeline
    from runtime.postprocess import Pose
    from runtime.session import PoseSession
    from viz.rerun_log import RerunLogger

    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        if args.model:
            model_path = Path(args.model)
        else:
            # exported in a child process, so this one holds no torch: its RSS is the runtime's
            model_path = Path(tmp) / "edge-random.onnx"
            subprocess.run([sys.executable, "-m", "benchmarks.soak", "--export-to", str(model_path),
                            "--seed", str(args.seed)], check=True, cwd=REPO)
        session = PoseSession(model_path, threads=args.threads)
        meta = session.metadata
        known = [o for o in meta.objects if o.name in BUILTIN][:3]
        if not known:
            raise PoselectrError(f"{model_path} knows none of the built-in synthetic objects; "
                                 "the soak renders them, so give a model trained on them")
        meshes = builtin_objects([o.name for o in known])
        source = SyntheticSource(meshes, obj_ids=[o.obj_id for o in known], frames=args.frames,
                                 seed=args.seed)
        pipeline = PosePipeline(session)
        rrd = Path(args.rrd) if args.rrd else Path(tmp) / "soak.rrd"
        logger = None if args.no_rerun else RerunLogger(
            f"save:{rrd}", app_id="poselectr-soak", max_fps=args.max_fps,
            jpeg_quality=args.jpeg_quality, flush_tick_s=args.flush_tick)
        if args.inject_leak_kb:
            print(f"(self-test of the gate: keeping {args.inject_leak_kb} KB per frame alive)")
        leak: list[bytes] = []
        names = {o.obj_id: o.name for o in meta.objects}
        rss_start = rss_mb()
        samples: list[tuple[int, float]] = []
        invalid = 0
        t0 = time.perf_counter()
        render_s = 0.0
        log_s = 0.0
        try:
            it = iter(source)
            done = 0
            while True:
                r0 = time.perf_counter()
                frame = next(it, None)
                render_s += time.perf_counter() - r0
                if frame is None:
                    break
                poses = pipeline.process(frame, source.boxes_for(frame))
                invalid += sum(not p.valid for p in poses)
                l0 = time.perf_counter()
                gts = [Pose(obj_id=g.obj_id, name=names.get(g.obj_id, str(g.obj_id)), R=g.R, t=g.t,
                            box=None, crop=(0.0, 0.0, 0.0)) for g in frame.gt]
                if logger is not None:
                    logger.log_frame(frame.index, frame.image, frame.K,
                                     [p for p in poses if p.valid], list(meta.objects),
                                     pipeline.last_timings.as_dict(), gt_poses=gts,
                                     track=f"onnx_{meta.precision}")
                log_s += time.perf_counter() - l0
                if args.inject_leak_kb:
                    leak.append(np.ones(args.inject_leak_kb * 1024, np.uint8).tobytes())
                done += 1
                if done % args.sample_every == 0 or done in (args.warmup, args.frames):
                    samples.append((done, rss_mb()))
                    if not args.quiet and done % (args.sample_every * 10) == 0:
                        print(f"  {done:6d} frames  RSS {samples[-1][1]:7.1f} MB  "
                              f"{done / (time.perf_counter() - t0):5.1f} FPS", flush=True)
        finally:
            source.close()
            if logger is not None:
                logger.close()
        elapsed = time.perf_counter() - t0
        rrd_mb = rrd.stat().st_size / 1e6 if rrd.exists() else 0.0
    verdict = analyse(samples, args.warmup, args.max_growth_mb, rss_start)
    stats = pipeline.stats
    info = {
        "model": str(args.model or "random-weight edge fp32 (block, can, cone)"),
        "frames": stats.frames, "crops": stats.crops, "invalid_poses": invalid,
        "seconds": elapsed, "fps_wall": stats.frames / elapsed if elapsed else 0.0,
        "render_ms": 1e3 * render_s / max(stats.frames, 1),
        "rerun_ms": 1e3 * log_s / max(stats.frames, 1),
        **{f"{s}_ms": stats.mean(s) for s in ("preprocess", "inference", "postprocess")},
        "rrd_mb": rrd_mb, "no_rerun": args.no_rerun, "flush_tick_s": args.flush_tick, "max_fps": args.max_fps,
        "jpeg_quality": args.jpeg_quality,
        "samples": samples,
    }
    return verdict, info


def table(v: Verdict, info: dict, warmup: int) -> str:
    rows = [
        ("frames", f"{v.frames}"),
        ("RSS at start (model loaded)", f"{v.rss_start_mb:.1f} MB"),
        (f"RSS after warm-up ({warmup} frames)", f"{v.rss_warm_mb:.1f} MB"),
        ("RSS at end", f"{v.rss_end_mb:.1f} MB"),
        ("RSS peak (of the samples)", f"{v.rss_peak_mb:.1f} MB"),
        ("growth after warm-up", f"{v.growth_mb:+.1f} MB (bound {v.bound_mb:g} MB)"),
        ("slope after warm-up", f"{v.slope_mb_per_1000:+.2f} MB per 1000 frames"),
        ("wall clock", f"{info['seconds']:.0f} s, {info['fps_wall']:.1f} FPS (render, run, log)"),
        ("per frame", f"render {info['render_ms']:.1f} ms, preprocess {info['preprocess_ms']:.2f}, "
                      f"inference {info['inference_ms']:.2f}, postprocess {info['postprocess_ms']:.2f}, "
                      f"rerun {info['rerun_ms']:.2f} ms"),
        ("recording", "none (--no-rerun)" if info["no_rerun"] else
                      f"{info['rrd_mb']:.1f} MB .rrd (JPEG q{info['jpeg_quality']}, images <= "
                      f"{info['max_fps']:g}/s)"),
        ("poses", f"{info['crops']} ({info['invalid_poses']} flagged invalid)"),
        ("verdict", "PASS" if v.ok else "FAIL: memory grows"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"| {k.ljust(width)} | {val} |" for k, val in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--model", help="exported .onnx (default: a random-weight edge model)")
    p.add_argument("--warmup", type=int, default=None,
                   help="frames not counted as growth (default: min(500, frames // 5))")
    p.add_argument("--max-growth-mb", type=float, default=50.0)
    p.add_argument("--max-fps", type=float, default=10.0, help="images logged per second at most")
    p.add_argument("--jpeg-quality", type=int, default=75)
    p.add_argument("--rrd", help="keep the recording here (default: a temporary file)")
    p.add_argument("--sample-every", type=int, default=100, help="frames between RSS samples")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the figures and samples as JSON")
    p.add_argument("--inject-leak-kb", type=int, default=0, help=argparse.SUPPRESS)  # gate self-test
    p.add_argument("--no-rerun", action="store_true", help="log nothing (to tell growth apart)")
    p.add_argument("--flush-tick", type=float, default=None, metavar="S",
                   help="Rerun batching tick [s] (default: RerunLogger's, 2 s when saving)")
    p.add_argument("--export-to", help=argparse.SUPPRESS)  # the child that exports the model
    p.add_argument("-q", "--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.export_to:
        export_random_edge_model(Path(args.export_to), args.seed)
        return 0
    from runtime.errors import PoselectrError

    if args.frames <= 0 or args.sample_every <= 0:
        print("error: --frames and --sample-every must be positive", file=sys.stderr)
        return 2
    if args.warmup is None:
        args.warmup = min(500, args.frames // 5)
    if not 0 <= args.warmup < args.frames:
        print(f"error: --warmup must lie in [0, {args.frames})", file=sys.stderr)
        return 2
    try:
        verdict, info = soak(args)
    except PoselectrError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(verdict, info, args.warmup))
    if args.json:
        Path(args.json).write_text(json.dumps({"verdict": asdict(verdict), **info}, indent=1))
    return 0 if verdict.ok else 1


if __name__ == "__main__":
    sys.exit(main())
