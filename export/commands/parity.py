"""`poselectr parity`: PyTorch vs ONNX fp32 vs int8 on held-out crops, with CI gates."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from runtime.arg_types import add_precision, add_test_time_crops, non_negative_int

HELP = "compare PyTorch, ONNX fp32 and int8 poses on held-out crops; non-zero exit if a gate fails"

# Crops scored by `--target aarch64` unless --limit says otherwise: emulation runs the edge int8
# model at about 0.35 s a crop, so 200 crops take about 1.5 min per file, and at 200 one crop
# is 0.5 accuracy points, fine enough for the 1-point gate to mean something.
TARGET_DEFAULT_CROPS = 200
# fp32 files are compared on the first crops of that subset only: qemu runs aarch64 float kernels
# about 40x slower than the int8 ones (some 15 s a crop of the edge model here), and fp32 has to
# agree to float precision, which a few crops show as well as many.
TARGET_FP32_CROPS = 8
FP32_KERNEL_DRIFT_MM = 0.01


def add_arguments(p: argparse.ArgumentParser) -> None:
    from poselectr.data.arguments import add_data_arguments

    p.add_argument("--checkpoint", type=Path, help="PyTorch checkpoint, the reference (host parity)")
    p.add_argument("--onnx", type=Path, help="fp32 ONNX model")
    p.add_argument("--int8", type=Path, action="append", default=[],
                   help="int8 model(s) to compare (repeatable, e.g. one per calibration method)")
    add_data_arguments(p)
    p.add_argument("--max-add-drop", type=float, default=None, help="gate: accuracy points")
    p.add_argument("--max-drift-mm", type=float, default=None, help="gate: fp32 mean ADD drift")
    p.add_argument("--target", choices=("host", "aarch64"), default="host",
                   help="host: PyTorch vs ONNX here; aarch64: each ONNX file on an emulated aarch64 "
                        "CPU (scripts/aarch64_env.sh) vs the same file here, on the same crops "
                        f"(default {TARGET_DEFAULT_CROPS} crops, fp32 files on the first {TARGET_FP32_CROPS}; "
                        "int8 gates "
                        f"default to 1 point and 1 mm, fp32 ones to {FP32_KERNEL_DRIFT_MM} mm)")
    p.add_argument("--out", type=Path, default=Path("parity"), help="writes OUT.json and OUT.md")
    p.add_argument("--threads", type=non_negative_int, default=2, help="threads (0: one per core)")
    p.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime",
                   help="inference engine for the ONNX backends (host parity) (openvino: pip install openvino)")
    add_precision(p)  # bf16 runs the fp32 file in bf16 too: its row is gated as int8's are
    add_test_time_crops(p)


def file_labels(paths: list[Path]) -> list[str]:
    """A report label per model file: its name, or its path where two files share a name (the
    same export written to one folder per calibration method), so no backend hides another."""
    names = [Path(p).name for p in paths]
    return [str(p) if names.count(n) > 1 else n for p, n in zip(paths, names)]


def parity(checkpoint: Path, onnx: Path, int8: list[Path], data: Path, split: str, limit: int,
           gates, threads: int = 2, batch_size: int = 64, targets=None, detections=None,
           backend: str = "onnxruntime", test_time_crops: int = 1, precision: str = "fp32") -> dict:
    import torch

    from export.parity import run_parity
    from poselectr.checkpoint import camera_roll_of, model_from_checkpoint
    from poselectr.evaluate import evaluation_set, objects_from_checkpoint, torch_predictor
    from runtime.errors import PoselectrError
    from runtime.metadata import same_depth_correction
    from runtime.session import open_session
    from runtime.test_time_crops import check_turns

    torch.set_num_threads(threads or os.cpu_count() or 1)  # 0: one per core, as ONNX Runtime
    model, cfg, ckpt = model_from_checkpoint(checkpoint)
    check_turns(test_time_crops, camera_roll_of(ckpt, str(checkpoint)), str(checkpoint))
    objects = objects_from_checkpoint(ckpt)
    backends = {"pytorch": torch_predictor(model)}
    tag = ("" if backend == "onnxruntime" else f"{backend}_") + ("" if precision == "fp32" else f"{precision}_")
    int8_named = [(f"{tag}onnx_int8:{label}", p) for label, p in zip(file_labels(int8), int8)]
    for name, path in [(f"{tag}onnx_fp32", onnx), *int8_named]:
        sess = open_session(path, backend, threads=threads, precision=precision)
        if [o.obj_id for o in sess.metadata.objects] != [o.obj_id for o in objects]:
            raise PoselectrError(f"{path} was exported for other objects than {checkpoint}")
        if not same_depth_correction(sess.metadata.objects, objects):
            # the runtime decodes with the file's correction: a stale one would ship untested poses
            raise PoselectrError(f"{path} carries another depth correction, box refinement or paint check than "
                                 f"{checkpoint} (`poselectr fit-depth`); re-export it from the checkpoint")
        if sess.metadata.crop_geometry != cfg.model.crop_geometry:
            raise PoselectrError(f"{path} {'reads' if sess.metadata.crop_geometry else 'does not read'} the crop "
                                 f"geometry and {checkpoint} {'does' if cfg.model.crop_geometry else 'does not'}; "
                                 "re-export it from the checkpoint")
        if sess.metadata.rotation != cfg.model.rotation:
            raise PoselectrError(f"{path} decodes {sess.metadata.rotation} rotations but {checkpoint} "
                                 f"predicts {cfg.model.rotation} ones; re-export it from the checkpoint")
        check_turns(test_time_crops, sess.metadata.camera_roll, str(path))
        backends[name] = sess.infer
    m = cfg.model
    crops = evaluation_set(data, split, objects, m.input_size, m.translation, m.rotation, limit=limit,
                           targets=targets, detections=detections, test_time_crops=test_time_crops)
    report = run_parity(backends, lambda: crops.batches(batch_size), m.translation, list(objects),
                        crops.points, gates, m.rotation, progress_total=len(crops))
    report["test_time_crops"] = test_time_crops
    report["precision"] = precision
    return report


def target_parity(models: list[Path], data: Path, split: str, limit: int, gates, target: str = "aarch64",
                  threads: int = 2, batch_size: int = 64, targets=None, detections=None) -> dict:
    """Each ONNX file on the emulated `target` against the same file on this host, same crops.

    Returns:
        {"target", "machines", "onnxruntime", "models": {file name: run_parity report with the
        host as reference}, "passed", "n", "emulated_seconds"}.
    """
    import platform
    from dataclasses import replace

    import numpy as np
    import onnxruntime

    from export.emulated import ReplayPredictor, emulated_outputs
    from export.parity import run_parity
    from poselectr.evaluate import evaluation_set
    from runtime.errors import PoselectrError
    from runtime.geometry import crop_geometry
    from runtime.metadata import same_depth_correction
    from runtime.session import PoseSession

    if not models:
        raise PoselectrError(f"--target {target} compares ONNX files: give --onnx and/or --int8")
    sessions = {Path(m): PoseSession(m, threads=threads) for m in models}
    meta = next(iter(sessions.values())).metadata
    for path, sess in sessions.items():
        if [o.obj_id for o in sess.metadata.objects] != [o.obj_id for o in meta.objects]:
            raise PoselectrError(f"{path} was exported for other objects than {models[0]}")
        if not same_depth_correction(sess.metadata.objects, meta.objects):
            raise PoselectrError(f"{path} carries another depth correction, box refinement or paint check than "
                                 f"{models[0]} (`poselectr fit-depth`); compare files exported from one checkpoint")
    crops = evaluation_set(data, split, meta.objects, meta.input_size, meta.translation, meta.rotation,
                           limit=limit, targets=targets, detections=detections)
    host = platform.machine()
    report: dict = {"target": target, "machines": {"host": host}, "onnxruntime": {"host": onnxruntime.__version__},
                    "models": {}, "passed": True, "n": len(crops), "emulated_seconds": {}}
    for label, (path, sess) in zip(file_labels(list(sessions)), sessions.items()):
        fp32 = sess.metadata.precision == "fp32"
        batches = list(crops.batches(batch_size, limit=TARGET_FP32_CROPS if fp32 else 0))
        images = np.concatenate([b["image"] for b in batches])
        obj_index = np.concatenate([b["obj_index"] for b in batches])
        geometry = crop_geometry(np.concatenate([b["K"] for b in batches]), np.concatenate([b["box"] for b in batches]))
        outputs, facts = emulated_outputs(path, images, obj_index, target,
                                          geometry=geometry if sess.metadata.crop_geometry else None)
        report["machines"]["target"], report["onnxruntime"]["target"] = facts["machine"], facts["onnxruntime"]
        report["emulated_seconds"][label] = facts["seconds"]
        backends = {f"{host}:{label}": sess.infer, f"{target}:{label}": ReplayPredictor(images, outputs)}
        # float kernels must agree to float precision; int8 ones are held to the shipping gates
        model_gates = replace(gates, max_add_drop=None, max_drift_mm=FP32_KERNEL_DRIFT_MM) if fp32 else gates
        r = run_parity(backends, lambda b=batches: iter(b), meta.translation, list(meta.objects), crops.points,
                       model_gates, meta.rotation)
        report["models"][label] = r
        report["passed"] &= r["passed"]
    return report


def target_markdown(report: dict) -> str:
    from export.parity import parity_markdown

    m, v = report["machines"], report["onnxruntime"]
    lines = [f"{report['target']} (emulated, onnxruntime {v.get('target')}) vs {m['host']} (onnxruntime "
             f"{v['host']}); emulated seconds are not device timings", ""]
    for name, r in report["models"].items():
        lines += [f"### {name} ({r['n']} crops)", "", parity_markdown(r)]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from export.parity import Gates, parity_markdown, save_report
    from runtime.errors import PoselectrError
    from runtime.output_paths import check_output_file
    from runtime.session import check_precision

    if args.target == "host":
        check_precision(args.backend, args.precision)  # before the checkpoint and the crops load
    # the reports are written after minutes of inference (emulated aarch64: many): check now
    if not args.out.name or args.out.name in (".", "..") or args.out.is_dir():
        raise PoselectrError(f"--out {args.out} is a folder; it takes a file prefix (writes OUT.json and "
                             f"OUT.md), such as {args.out / 'parity'}")
    check_output_file(args.out.with_suffix(".json"), "--out")
    check_output_file(args.out.with_suffix(".md"), "--out")
    if args.target != "host":
        if args.precision != "fp32":
            raise PoselectrError("--precision is for host parity on OpenVINO; an emulated target runs ONNX Runtime "
                                 "in fp32")
        if args.test_time_crops != 1:
            raise PoselectrError("--test-time-crops is for host parity (PyTorch vs ONNX); an emulated "
                                 "target compares each file's single crops with the same file here")
        gates = Gates(1.0 if args.max_add_drop is None else args.max_add_drop,
                      1.0 if args.max_drift_mm is None else args.max_drift_mm, drift_int8=True)
        models = ([args.onnx] if args.onnx else []) + list(args.int8)
        report = target_parity(models, args.data, args.split, args.limit or TARGET_DEFAULT_CROPS, gates,
                               args.target, args.threads, args.batch_size, args.targets, args.detections)
        text = target_markdown(report)
        print(text)
        save_report(report, args.out, text)
        print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")
        return 0 if report["passed"] else 1
    if args.checkpoint is None or args.onnx is None:
        raise PoselectrError("parity needs --checkpoint and --onnx (or --target aarch64 with ONNX files only)")
    report = parity(args.checkpoint, args.onnx, args.int8, args.data, args.split, args.limit,
                    Gates(args.max_add_drop, args.max_drift_mm), args.threads, args.batch_size,
                    args.targets, args.detections, args.backend, args.test_time_crops, args.precision)
    print(parity_markdown(report))
    save_report(report, args.out)
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")
    return 0 if report["passed"] else 1
