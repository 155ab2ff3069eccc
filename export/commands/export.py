"""`poselectr export`: checkpoint -> simplified fp32 ONNX (+ int8), an export report (JSON)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "export a checkpoint to ONNX fp32 (onnxsim) and optionally int8 (QDQ static quantization)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path, help="fp32 model path (model.onnx)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--dynamic-batch", action="store_true", help="symbolic batch axis (default: 1)")
    p.add_argument("--int8", action="store_true", help="also write OUT with .int8.onnx")
    p.add_argument("--sparsemax", default="fixed-point", choices=["fixed-point", "sort"],
                   help="how sparsemax is written: sort-free fixed point with the steps the "
                        "--calib crops need (default, faster in ONNX Runtime) or TopK sort")
    p.add_argument("--calib", type=Path, help="calibration set folder, or a BOP dataset root")
    p.add_argument("--calib-split", default="train", help="split of a BOP --calib dataset")
    p.add_argument("--calib-samples", type=int, default=256, help="calibration crops (0: all)")
    p.add_argument("--calib-method", default="mse", choices=["mse", "minmax", "percentile", "entropy"],
                   help="activation ranges: mse (default) clips each to its least rounding error "
                        "on the calibration crops; minmax keeps their whole range")
    p.add_argument("--int8-weights", default="portable", choices=["portable", "s8"],
                   help="portable (default): uint8 GEMM weights, exact on every CPU; s8: int8 "
                        "weights everywhere, for VNNI x86-64 or ARM targets only: it saturates "
                        "on AVX2-only x86-64 (-5 points there)")
    p.add_argument("--reduce-range", action="store_true",
                   help="7-bit weights: ONNX Runtime's own remedy for int16 saturation on AVX2-only "
                        "x86-64; the portable default needs none (7-bit doubled the edge model's drift)")
    p.add_argument("--int8-rounding", default="sequential", choices=["sequential", "gptq", "nearest"],
                   help="sequential (default): fit the convolutions' int8 weights layer after "
                        "layer to the int8 inputs the layers before them give them, fp32's outputs "
                        "the target, and correct their biases (the edge model drifted 1.4 mm from "
                        "PyTorch instead of 1.6; a few minutes); gptq: each layer rounded against "
                        "fp32's own inputs (2.1 mm instead of 3.1); nearest: each weight to its "
                        "nearest grid point")
    p.add_argument("--int8-adds", default="float", choices=["float", "fused"],
                   help="float (default): the residual adds of quantized activations run in float, "
                        "so they compute the same on x86-64 and ARM; fused: left to ONNX Runtime's "
                        "QLinearAdd, whose rounding differs between the two")
    p.add_argument("--int8-boundaries", default="float", choices=["float", "quantized"],
                   help="float (default): no quantization where int8 computes nothing: the image "
                        "input and the Gemm/MatMul outputs only float ops read (the edge model "
                        "drifted 1.6 mm from fp32 instead of 2.1, at the same speed); quantized: "
                        "the quantizer's own graph")
    p.add_argument("--max-add-drop", type=float, default=None,
                   help="accuracy-aware int8: fall layers back to float until the ADD(-S) drop "
                        "on --val-data is within P points")
    p.add_argument("--max-drift-mm", type=float, default=None,
                   help="accuracy-aware int8 by pose drift: fall the most damaged layers back to "
                        "float until the mean ADD between int8 and fp32 poses on --val-data is "
                        "within this many mm")
    p.add_argument("--models", type=Path, metavar="ROOT",
                   help="a BOP dataset root whose meshes give the objects' outlines (the points "
                        "the tracker centres boxes on), for checkpoints trained before they "
                        "existed; default: the checkpoint's own")
    p.add_argument("--val-data", type=Path, help="BOP root for --max-add-drop (default: --calib)")
    p.add_argument("--val-split", default="test")
    p.add_argument("--val-samples", type=int, default=400)


def int8_path(fp32: Path) -> Path:
    return fp32.with_name(fp32.name.removesuffix(".onnx") + ".int8.onnx")


def calibration_arrays(calib: Path, meta, split: str, samples: int):
    """(images (N,3,S,S) float32, obj_index (N,), sha256, geometry (N,3) float32 or None) from a
    calibration set or BOP root.

    BOP crops are made by the runtime's own Preprocessor from the frame and the GT box, so int8
    ranges are calibrated on exactly what the deployed runtime feeds the model; with them comes
    each crop's `runtime.geometry.crop_geometry`, for a model that reads it (`meta.crop_geometry`;
    a calibration set folder does not store it: None).
    """
    from export.calib_set import calibration_hash, load_calibration_set
    from runtime.errors import PoselectrError

    if (calib / "meta.json").is_file():
        cs = load_calibration_set(calib, meta.input_size, expected_mean=meta.mean,
                                  expected_std=meta.std, expected_colour=meta.colour)
        n = min(samples, len(cs)) if samples else len(cs)
        return (cs.images[:n].astype("float32"), cs.obj_index[:n].astype("int64"),
                cs.sha256 if n == len(cs) else calibration_hash(cs.images[:n], cs.obj_index[:n]), None)
    if (calib / "models" / "models_info.json").is_file():
        images, idx, geometry = runtime_crops(calib, split, meta, samples)
        return images, idx, calibration_hash(images, idx), geometry if meta.crop_geometry else None
    raise PoselectrError(f"--calib {calib} is neither a calibration set (meta.json) nor a BOP "
                         "dataset root (models/models_info.json)")


def runtime_crops(root: Path, split: str, meta, samples: int, seed: int = 0):
    """(images (N,3,S,S) float32, obj_index (N,) int64, geometry (N,3) float32): crops of a BOP
    split made by runtime.preprocess (the deployed code path), and their crop geometry."""
    import cv2
    import numpy as np

    from poselectr.data.bop import BopReader
    from runtime.errors import PoselectrError
    from runtime.geometry import crop_geometry
    from runtime.preprocess import Preprocessor

    reader = BopReader(root)
    ids = [o.obj_id for o in meta.objects]
    inst = [i for i in reader.instances(split) if i.obj_id in ids]
    if not inst:
        raise PoselectrError(f"{root}/{split} has no instances of the model's objects {ids}")
    n = min(samples, len(inst)) if samples else len(inst)
    pick = np.random.default_rng(seed).choice(len(inst), size=n, replace=False)
    pre = Preprocessor(meta, None, undistort=False)
    images, idx, geometry = [], [], []
    for k in sorted(pick):
        it = inst[k]
        frame = cv2.imread(str(it.rgb_path), cv2.IMREAD_COLOR)
        batch, squares = pre.crop_boxes(pre.prepare_frame(frame), [tuple(float(v) for v in it.bbox_visib)])
        images.append(batch[0])
        idx.append(meta.object_index(it.obj_id))
        geometry.append(crop_geometry(it.K, squares[0]))
    return (np.stack(images).astype(np.float32), np.array(idx, dtype=np.int64),
            np.stack(geometry).astype(np.float32))


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse contradictory or out-of-range flags before any export work (and before --out is
    overwritten).

    Raises:
        PoselectrError: naming the flag and what it takes.
    """
    from runtime.errors import PoselectrError
    from runtime.output_paths import check_output_file

    check_output_file(args.out, "--out", (".onnx",))
    if args.int8 and args.calib is None:
        raise PoselectrError("--int8 needs --calib (a calibration set folder or a BOP root)")
    if args.calib_samples < 0:
        raise PoselectrError(f"--calib-samples takes a count >= 1 (0: every crop of a calibration "
                             f"set folder), got {args.calib_samples}")
    budgets = [f for f, v in (("--max-add-drop", args.max_add_drop), ("--max-drift-mm", args.max_drift_mm))
               if v is not None]
    if len(budgets) == 2:
        raise PoselectrError("pass one budget: --max-add-drop (accuracy points) or "
                             "--max-drift-mm (pose drift against fp32)")
    if budgets and not args.int8:
        raise PoselectrError(f"{budgets[0]} is a budget for the int8 file: add --int8 (and --calib)")
    int8_only = [f for f, given in (("--int8-weights", args.int8_weights != "portable"),
                                    ("--reduce-range", args.reduce_range),
                                    ("--int8-rounding", args.int8_rounding != "sequential"),
                                    ("--int8-adds", args.int8_adds != "float"),
                                    ("--int8-boundaries", args.int8_boundaries != "float")) if given]
    if int8_only and not args.int8:
        raise PoselectrError(f"{int8_only[0]} sets how the int8 file is quantized: add --int8 (and --calib)")
    if args.val_samples < 1:
        raise PoselectrError(f"--val-samples takes a count >= 1, got {args.val_samples}")


def _layer_progress(layer: int, layers: int, name: str) -> None:
    """One line, rewritten in place, as sequential rounding fits each layer."""
    import sys

    sys.stderr.write(f"\rint8 sequential rounding: layer {layer}/{layers} {name[:48]:48s}"
                     + ("\n" if layer == layers else ""))
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    import time
    from dataclasses import asdict, replace

    from export.onnx_export import export_onnx
    from poselectr.checkpoint import camera_roll_of, model_from_checkpoint, model_metadata
    from poselectr.data.outline import with_outlines
    from poselectr.evaluate import objects_from_checkpoint
    from runtime.model_file import atomic_write_bytes, read_metadata, set_metadata, write_model

    check_arguments(args)
    t0 = time.perf_counter()
    model, cfg, ckpt = model_from_checkpoint(args.checkpoint)
    objects = objects_from_checkpoint(ckpt)
    if args.models is not None:
        objects = with_outlines(objects, args.models)
    meta = model_metadata(cfg, objects, camera_roll=camera_roll_of(ckpt, str(args.checkpoint)))
    calib = (calibration_arrays(args.calib, meta, args.calib_split, args.calib_samples)
             if args.calib is not None else None)
    if args.int8 and meta.crop_geometry and calib[3] is None:
        from runtime.errors import PoselectrError

        raise PoselectrError(f"--calib {args.calib}: this model reads each crop's place in the frame "
                             "(--crop-geometry), which a calibration set folder does not store; "
                             "calibrate it from a BOP root (--calib ROOT)")
    info = export_onnx(model, meta, args.out, opset=args.opset, dynamic_batch=args.dynamic_batch,
                       sparsemax=args.sparsemax, probe=(calib[0], calib[1], calib[3]) if calib else None)
    report = {"fp32": {**asdict(info), "path": str(info.path),
                       "bytes": args.out.stat().st_size}}
    print(f"fp32: {args.out} ({report['fp32']['bytes'] / 1e6:.2f} MB, opset {info.opset}, "
          f"{info.nodes_before_simplify} -> {info.nodes_after_simplify} nodes after onnxsim, "
          f"max |onnx - torch| {info.max_abs_diff_vs_torch:.2e})")
    if info.sparsemax_steps:
        print(f"sparsemax: fixed point, steps per attention layer {info.sparsemax_steps} "
              f"(counted on {'the --calib crops' if calib else 'random crops'} + margin)")
    if args.int8:
        images, idx, digest, geometry = calib
        # Stamp the calibration hash into the fp32 model too: both files name the same set.
        import onnx

        proto = onnx.load(str(args.out))
        meta = replace(read_metadata(args.out), calibration_hash=digest)
        set_metadata(proto, meta)
        write_model(proto, args.out)
        out8 = int8_path(args.out)
        if args.max_add_drop is not None or args.max_drift_mm is not None:
            from export.accuracy_aware import quantize_with_accuracy_control

            val = args.val_data or args.calib
            by_drift = args.max_drift_mm is not None
            # drift as a score: fp32 scores 0 against itself, int8 minus its drift, so "drop"
            # is the drift in mm and the same loop serves both budgets
            evaluate = (onnx_drift_evaluator(val, args.val_split, args.val_samples, args.out)
                        if by_drift else onnx_evaluator(val, args.val_split, args.val_samples))
            budget = args.max_drift_mm if by_drift else args.max_add_drop
            aa = quantize_with_accuracy_control(args.out, out8, images, idx, evaluate, budget,
                                                args.calib_method, reduce_range=args.reduce_range,
                                                weights=args.int8_weights, geometry=geometry,
                                                rounding=args.int8_rounding,
                                                float_adds=args.int8_adds == "float",
                                                float_boundaries=args.int8_boundaries == "float")
            res = aa.result
            report["accuracy_aware"] = {"budget": "drift_mm" if by_drift else "add_points",
                                        "fp32_score": aa.fp32_accuracy,
                                        "int8_score": aa.int8_accuracy, "drop": aa.drop,
                                        "fell_back": aa.fell_back, "trials": aa.trials,
                                        "within_budget": aa.drop <= budget}
            what = (f"mean ADD drift against fp32 {aa.drop:.2f} mm (budget {budget} mm)" if by_drift
                    else f"fp32 {aa.fp32_accuracy:.1f}%, int8 {aa.int8_accuracy:.1f}% "
                         f"(drop {aa.drop:.2f} pts, budget {budget})")
            print(f"accuracy-aware: {what}; {len(aa.trials)} trials; fell back: "
                  f"{aa.fell_back or 'none'}")
        else:
            from export.quantize import quantize_int8

            res = quantize_int8(args.out, out8, images, idx, args.calib_method, reduce_range=args.reduce_range,
                                weights=args.int8_weights, geometry=geometry,
                                rounding=args.int8_rounding, float_adds=args.int8_adds == "float",
                                float_boundaries=args.int8_boundaries == "float",
                                progress=_layer_progress)
        report["int8"] = {"path": str(out8), "bytes": out8.stat().st_size, "method": res.method,
                          "calibration_samples": len(images), "calibration_hash": digest,
                          "reduce_range": args.reduce_range, "weights": args.int8_weights,
                          "rounding": args.int8_rounding, "adds": args.int8_adds,
                          "boundaries": args.int8_boundaries,
                          "kept_float": res.excluded_nodes, "dequantize_nodes": res.quantized_nodes}
        print(f"int8: {out8} ({report['int8']['bytes'] / 1e6:.2f} MB, {res.method}, "
              f"{len(images)} calibration crops, {args.int8_weights} weights, "
              f"{args.int8_rounding} rounding, {args.int8_adds} adds, {args.int8_boundaries} boundaries, "
              f"{len(res.excluded_nodes)} nodes kept float)")
    report["seconds"] = time.perf_counter() - t0
    rep = args.out.with_name(args.out.name.removesuffix(".onnx") + ".export.json")
    text = json.dumps(report, indent=1, default=str)
    atomic_write_bytes(rep, lambda f: f.write(text.encode()))  # no half report after a kill
    print(f"report: {rep} ({report['seconds']:.1f} s)")
    return 0


def _onnx_records(root: Path, split: str, samples: int):
    """(records, cache): ``records(path)`` runs an ONNX file (ORT) on `samples` crops of a BOP
    split and returns (its PoseRecords, its metadata); the crops and the model points
    (``cache["points"]``) are loaded once, by the first call, and shared by every later file."""
    from poselectr.evaluate import evaluation_set
    from runtime.session import PoseSession

    cache: dict = {}

    def records(path: Path):
        sess = PoseSession(path, threads=2)
        meta = sess.metadata
        if "crops" not in cache:
            cache["crops"] = evaluation_set(root, split, meta.objects, meta.input_size,
                                            meta.translation, meta.rotation, limit=samples)
            cache["points"] = cache["crops"].points
        return cache["crops"].predict(sess.infer), meta

    return records, cache


def onnx_drift_evaluator(root: Path, split: str, samples: int, reference: Path):
    """model path -> minus the mean ADD [mm] between its poses and `reference`'s (fp32) on
    `samples` crops of a BOP split: 0 for the reference itself, as `onnx_evaluator`'s scale
    would say "no drop"."""
    from export.parity import drift

    run, cache = _onnx_records(root, split, samples)

    def records(path: Path):
        return run(path)[0]

    def evaluate(path: Path) -> float:
        if Path(path) == Path(reference):
            return 0.0
        if "ref" not in cache:
            cache["ref"] = records(reference)
        return -drift(cache["ref"], records(path), cache["points"])["all"]["add_mm_mean"]

    return evaluate


def onnx_evaluator(root: Path, split: str, samples: int):
    """model path -> ADD(-S) 0.1d accuracy [%] on `samples` crops of a BOP split (ORT)."""
    run, cache = _onnx_records(root, split, samples)

    def evaluate(path: Path) -> float:
        recs, _ = run(path)
        return cache["crops"].score(recs)["mean"]["add_or_adds"]

    return evaluate
