"""`poselectr fit-depth`: fit the off-axis depth correction and the box refinement on validation
scenes, write a checkpoint.

The model's poses on a validation split (never the split you will report) give, per object,
the depth bias as a function of the off-axis angle (`poselectr.depth_fit`), then the scale bias
of the translation fitted to each detection box (`poselectr.box_refinement`, `runtime.box_fit`;
the root's meshes give the objects' outlines), and with `--paint-check` which objects' spins
the paint check settles (`poselectr.paint_fit`, `runtime.paint_check`); the output checkpoint
is the same model with them in its objects, which `eval`, `export` (into the model file's metadata), `parity`, `run` and
`demo` apply. Before it writes, a held-out estimate is printed: ADD(-S) with the corrections
fitted on the even image ids scored on the odd ones and vice versa.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = ("fit a per-object off-axis depth correction and box refinement on validation scenes; write a "
        "checkpoint carrying them")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from poselectr import box_refinement, depth_fit
    from poselectr.data.arguments import add_data_arguments
    from runtime.arg_types import non_negative_int, positive_int

    p.add_argument("--checkpoint", type=Path, required=True, help="PyTorch checkpoint (.pt)")
    add_data_arguments(p, default_split="train")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (.pt); may be --checkpoint")
    p.add_argument("--update-model", type=Path, action="append", default=[], metavar="ONNX",
                   help="also write the correction into this file exported from --checkpoint (its "
                        "metadata only: the graph, and the int8 weights you validated, stay); repeatable. "
                        "Only its objects and config are checked: run `poselectr parity` on it after")
    p.add_argument("--max-log-error", type=float, default=depth_fit.MAX_ABS_LOG_ERROR, metavar="E",
                   help="fit on the crops whose |log(z_est / z_true)| is under E (default 0.1, ~10%%): "
                        "the bias, not the failures (for the box fits' bias too)")
    p.add_argument("--min-crops", type=positive_int, default=depth_fit.MIN_CROPS,
                   help="an object with fewer crops (or box fits) within --max-log-error is left "
                        "uncorrected (unrefined)")
    p.add_argument("--box-weight", type=float, default=box_refinement.DEFAULT_WEIGHT, metavar="W",
                   help="the box fit's share of the refined translation, 0..1 (default "
                        f"{box_refinement.DEFAULT_WEIGHT}; 0: no box refinement)")
    p.add_argument("--paint-check", action="store_true",
                   help="also fit the paint check: for each asymmetric object whose mesh is a solid of "
                        "revolution, keep the spin about its axis whose paint matches the crop, where "
                        "that gains on both halves of the root")
    p.add_argument("--threads", type=non_negative_int, default=2, help="threads (0: one per core)")


def run(args: argparse.Namespace) -> int:
    import os
    from dataclasses import asdict, replace

    import numpy as np
    import torch

    from export.parity import flips
    from poselectr import box_refinement, depth_fit, paint_fit
    from poselectr.checkpoint import model_from_checkpoint, save_checkpoint
    from poselectr.data.outline import with_outlines
    from poselectr.evaluate import evaluation_set, objects_from_checkpoint, torch_predictor
    from runtime.errors import PoselectrError
    from runtime.output_paths import check_output_file

    check_output_file(args.out, "--out", (".pt",))
    if not args.max_log_error > 0:
        raise PoselectrError(f"--max-log-error must be positive, got {args.max_log_error}")
    if not 0.0 <= args.box_weight <= 1.0:
        raise PoselectrError(f"--box-weight must be in 0..1, got {args.box_weight}")
    if args.split == "test":
        print("warning: fitting on the test split; report accuracy on other images than these",
              file=sys.stderr)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    model, cfg, ckpt = model_from_checkpoint(args.checkpoint)
    if "optimizer" in ckpt and Path(args.out).resolve() == Path(args.checkpoint).resolve():
        raise PoselectrError(f"--out {args.out} is the training state `train --resume` reads "
                             "(a last.pt); write the fitted checkpoint to another file")
    files = [_readable_model_file(f, objects_from_checkpoint(ckpt), cfg, args.checkpoint) for f in args.update_model]
    # refitting a corrected checkpoint starts again from the model's own translation
    raw = tuple(replace(o, depth_correction=(), box_fit=(), paint=(), spins=())
                for o in objects_from_checkpoint(ckpt))
    if args.box_weight > 0:
        # an object the root lacks has no crops either: it is left unrefined (warned below)
        raw = with_outlines(raw, args.data, "--data", missing_ok=True)
    m = cfg.model
    crops = evaluation_set(args.data, args.split, raw, m.input_size, m.translation, m.rotation,
                           limit=args.limit, targets=args.targets, detections=args.detections)
    print(f"{args.checkpoint}: poses of {len(crops)} crops of {args.data}/{args.split} ...", flush=True)
    records = crops.predict(torch_predictor(model), args.batch_size, progress="fit-depth")
    kw = dict(max_abs_log_error=args.max_log_error, min_crops=args.min_crops)
    fitted = depth_fit.fit_objects(records, raw, **kw)
    before = crops.score(records)
    held_out_records = depth_fit.cross_fitted(records, raw, **kw)
    held_out = crops.score(held_out_records)
    in_sample = depth_fit.apply(records, fitted)
    if args.box_weight > 0:
        fitted = box_refinement.fit_objects(in_sample, fitted, weight=args.box_weight, **kw)
        held_out_depth = held_out
        held_out = crops.score(box_refinement.cross_fitted(held_out_records, raw, weight=args.box_weight, **kw))

    absent = [o.name for o in fitted if not any(r.obj_id == o.obj_id for r in records)]
    if absent:
        print(f"warning: no crops of {', '.join(absent)} in {args.data}/{args.split}: left uncorrected "
              "(a correction the checkpoint had is dropped)", file=sys.stderr)
    print("\n| object | crops | c0 | c1 (per |r|^2) | mean abs log z error [%] (in sample) |")
    print("|---|---:|---:|---:|---:|")
    for o in fitted:
        idx = [i for i, r in enumerate(records) if r.obj_id == o.obj_id]
        gt = [records[i].t_gt for i in idx]
        if not o.depth_correction:
            print(f"| {o.name} | {len(idx)} | none: under {args.min_crops} crops within "
                  f"--max-log-error | | |")
            continue
        e0 = depth_fit.log_depth_error([records[i].t_est for i in idx], gt)
        e1 = depth_fit.log_depth_error([in_sample[i].t_est for i in idx], gt)
        c0, c1 = o.depth_correction
        print(f"| {o.name} | {len(idx)} | {c0:+.4f} | {c1:+.4f} | {100 * abs(e0).mean():.2f} -> "
              f"{100 * abs(e1).mean():.2f} |")
    if args.box_weight > 0:
        fits = box_refinement.box_fits(in_sample, fitted)
        print(f"\n| object | crops with a box fit | its scale bias [%] (t_fit divided by e^bias; the fit "
              f"is {args.box_weight:g} of the refined translation) |")
        print("|---|---:|---:|")
        for o in fitted:
            n = sum(1 for r, f in zip(in_sample, fits) if r.obj_id == o.obj_id and np.isfinite(f[2]))
            bias = (f"{100 * o.box_fit[1]:+.2f}" if o.box_fit
                    else f"none: under {args.min_crops} fits within --max-log-error")
            print(f"| {o.name} | {n} | {bias} |")
        d, r = held_out_depth["mean"]["add_or_adds"], held_out["mean"]["add_or_adds"]
        lo, hi = flips(held_out_depth, held_out, raw)["change_ci95"]
        print(f"\nheld out, the depth correction alone: mean ADD(-S) {d:.1f}%; the box refinement "
              f"{r - d:+.1f} (95% interval {lo:+.1f} .. {hi:+.1f})")
        if r < d:
            print("warning: the box refinement loses on held-out images of this root; refit with "
                  "--box-weight 0", file=sys.stderr)
    if args.paint_check:
        # decided on the poses the decoders give before it: depth-corrected and box-refined
        decoded = box_refinement.apply(in_sample, fitted) if args.box_weight > 0 else in_sample
        fitted, gains = paint_fit.fit_objects(crops, decoded, paint_fit.with_paint(fitted, args.data),
                                              args.batch_size)
        print("\n| object (a solid of revolution) | paint check's ADD(-S) gain, even ids [points] | odd ids | kept |")
        print("|---|---:|---:|---|")
        for o in fitted:
            if o.name in gains:
                g0, g1 = gains[o.name]
                print(f"| {o.name} | {g0:+.1f} | {g1:+.1f} | {'yes' if o.spins else 'no'} |")
        if not gains:
            print("no object for the paint check (an asymmetric solid of revolution with painted vertices)")
        else:
            print("(in sample; the held-out figure below leaves the paint check out)")
    b, h = before["mean"]["add_or_adds"], held_out["mean"]["add_or_adds"]
    change = flips(before, held_out, raw)
    lo, hi = change["change_ci95"]
    print(f"\nheld out (fitted on even image ids, scored on odd, and vice versa): mean ADD(-S) "
          f"{before['threshold_k']}d {b:.1f}% -> {h:.1f}% ({h - b:+.1f}, 95% interval {lo:+.1f} .. {hi:+.1f}; "
          f"{change['gained']} crops gained, {change['lost']} lost)")
    if h < b:
        print("warning: the corrections lose on held-out images of this root; the model's depth "
              "is not biased by the off-axis angle here (refit with --box-weight 0 to tell which), "
              "or the root holds too few crops", file=sys.stderr)
    # the model users get (an --ema last.pt's average), not a training state to resume
    payload = {k: ckpt[k] for k in ("epoch", "history", "best_metric", "camera_roll") if k in ckpt}
    payload.update(config=ckpt["config"], model=model.state_dict(),
                   objects=[asdict(o) for o in fitted],
                   depth_fit={"data": str(args.data), "split": args.split, "crops": len(records),
                              "limit": args.limit, "max_log_error": args.max_log_error,
                              "min_crops": args.min_crops, "box_weight": args.box_weight,
                              "paint_check": args.paint_check,
                              "held_out_before": b, "held_out_after": h, "held_out_change_ci95": [lo, hi]})
    save_checkpoint(args.out, payload)
    print(f"wrote {args.out}: `poselectr eval`, `export`, `parity` and the runtime apply its correction")
    for path, proto, meta in files:
        with_correction(proto, meta, fitted, path)
        print(f"wrote the correction into {path}'s metadata")
    return 0


def _readable_model_file(path: Path, objects, cfg, checkpoint: Path):
    """(path, onnx proto, metadata) of a model file exported from `checkpoint`, checked before
    anything is fitted or written."""
    import onnx

    from poselectr.config import ModelConfig
    from runtime.errors import PoselectrError
    from runtime.model_file import read_metadata

    meta = read_metadata(path)  # a clear error for a missing or foreign file
    try:  # through the dataclass, so a file written before a config field existed reads its default
        same_config = ModelConfig(**meta.model_config) == cfg.model
    except (TypeError, ValueError):
        same_config = False
    if [o.obj_id for o in meta.objects] != [o.obj_id for o in objects] or not same_config:
        raise PoselectrError(f"--update-model {path} was not exported from {checkpoint} (other objects or "
                             "another model config); give a file exported from it")
    return path, onnx.load(str(path)), meta


def with_correction(proto, meta, fitted, path: Path) -> None:
    """Write `meta` with the depth corrections, box refinements, outlines and paint checks of
    `fitted` (same objects, same order) into the model `proto` and save it at `path`, atomically."""
    from dataclasses import replace

    from runtime.model_file import set_metadata, write_model

    objects = tuple(replace(o, depth_correction=f.depth_correction, box_fit=f.box_fit,
                            outline=f.outline or o.outline, paint=f.paint, spins=f.spins)
                    for o, f in zip(meta.objects, fitted))
    set_metadata(proto, replace(meta, objects=objects))
    write_model(proto, path)
