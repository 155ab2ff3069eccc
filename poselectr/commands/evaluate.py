"""`poselectr eval`: per-object ADD(-S) 0.1d accuracy table, JSON, markdown, curve PNG, BOP CSV.

The model is a PyTorch checkpoint (`--checkpoint`) or a deployed ONNX file (`--model`, fp32 or
int8, run by the torch-free runtime's session); both are scored by one recipe on any BOP root,
with BOP's target selection and detections when given.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from runtime.arg_types import add_precision, add_test_time_crops, non_negative_int

HELP = "evaluate a checkpoint or an exported ONNX model on a BOP split: ADD(-S) per object, errors, AUC"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from poselectr.data.arguments import add_data_arguments

    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", type=Path, help="PyTorch checkpoint (.pt)")
    which.add_argument("--model", type=Path, help="exported ONNX model (.onnx, fp32 or int8), run by the runtime")
    add_data_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="folder for eval.json/.md/.png")
    p.add_argument("--exclude-selection", type=non_negative_int, default=0, metavar="N",
                   help="leave out the N crops that `poselectr train --val-limit N` validated on "
                        "(an online run validates on the `train` split), so a best.pt is judged "
                        "on crops that did not choose its epoch")
    p.add_argument("--k", type=float, default=0.1, help="threshold as a fraction of the diameter")
    add_test_time_crops(p)
    p.add_argument("--bop-csv", type=Path, help="also write BOP results CSV here")
    p.add_argument("--threads", type=non_negative_int, default=2, help="threads (0: one per core)")
    p.add_argument("--backend", choices=("onnxruntime", "openvino"), default="onnxruntime",
                   help="inference engine for the .onnx files (openvino: pip install openvino)")
    add_precision(p)


def evaluate_checkpoint(checkpoint: Path, data: Path, split: str, limit: int = 0,
                        batch_size: int = 64, k: float = 0.1, targets=None, detections=None,
                        exclude_selection: int = 0, test_time_crops: int = 1):
    """(summary, records, objects, title) of a checkpoint on a split (fp32 PyTorch)."""
    from poselectr.checkpoint import camera_roll_of, model_from_checkpoint
    from poselectr.evaluate import evaluation_set, objects_from_checkpoint, torch_predictor
    from runtime.test_time_crops import check_turns

    model, cfg, ckpt = model_from_checkpoint(checkpoint)
    check_turns(test_time_crops, camera_roll_of(ckpt, str(checkpoint)), str(checkpoint))
    objects = objects_from_checkpoint(ckpt)
    m = cfg.model
    crops = evaluation_set(data, split, objects, m.input_size, m.translation, m.rotation, limit=limit,
                           targets=targets, detections=detections, exclude_selection=exclude_selection,
                           test_time_crops=test_time_crops)
    summary, records = crops.evaluate(torch_predictor(model), batch_size, k, progress="eval")
    return summary, records, objects, f"{cfg.preset}/{cfg.variant}" + _crops_label(test_time_crops)


def evaluate_onnx(path: Path, data: Path, split: str, limit: int = 0, batch_size: int = 64,
                  k: float = 0.1, targets=None, detections=None, threads: int = 2,
                  backend: str = "onnxruntime", exclude_selection: int = 0, test_time_crops: int = 1,
                  precision: str = "fp32"):
    """(summary, records, objects, title) of an exported ONNX file, run by the runtime's session
    on `backend` (onnxruntime or openvino), its float operations in `precision`."""
    from poselectr.evaluate import evaluation_set
    from runtime.session import open_session
    from runtime.test_time_crops import check_turns

    sess = open_session(path, backend, threads=threads, precision=precision)
    meta = sess.metadata
    check_turns(test_time_crops, meta.camera_roll, str(path))
    crops = evaluation_set(data, split, meta.objects, meta.input_size, meta.translation, meta.rotation,
                           limit=limit, targets=targets, detections=detections,
                           exclude_selection=exclude_selection, test_time_crops=test_time_crops)
    summary, records = crops.evaluate(sess.infer, batch_size, k, progress="eval")
    engine = backend if precision == "fp32" else f"{backend}, {precision}"
    return summary, records, meta.objects, f"{Path(path).name} ({engine})" + _crops_label(test_time_crops)


def _crops_label(n: int) -> str:
    return f", {n} test-time crops" if n > 1 else ""


def run(args: argparse.Namespace) -> int:
    import torch

    from poselectr.evaluate import markdown_table, plot_accuracy_curves, save_summary
    from runtime.errors import PoselectrError
    from runtime.metrics import write_bop_csv
    from runtime.output_paths import check_output_file, check_output_folder, write_text_atomic
    from runtime.session import check_precision

    # checked now: they are written after the evaluation, which may take minutes
    if args.out:
        check_output_folder(args.out, "--out")
    if args.bop_csv:
        check_output_file(args.bop_csv, "--bop-csv", (".csv",))
    torch.set_num_threads(args.threads or os.cpu_count() or 1)  # 0: one per core, as ONNX Runtime
    common = dict(limit=args.limit, batch_size=args.batch_size, k=args.k, targets=args.targets,
                  detections=args.detections, exclude_selection=args.exclude_selection,
                  test_time_crops=args.test_time_crops)
    if args.model is None and args.precision != "fp32":
        raise PoselectrError(f"--precision {args.precision} is for an exported model on OpenVINO (--model X.onnx "
                             "--backend openvino); a checkpoint is evaluated in PyTorch fp32")
    if args.model is not None:
        check_precision(args.backend, args.precision)  # before the crops are cut
        summary, records, objects, title = evaluate_onnx(args.model, args.data, args.split,
                                                         threads=args.threads, backend=args.backend,
                                                         precision=args.precision, **common)
    else:
        summary, records, objects, title = evaluate_checkpoint(args.checkpoint, args.data, args.split, **common)
    summary["test_time_crops"] = args.test_time_crops  # so a multi-crop eval.json tells itself apart
    summary["precision"] = args.precision  # and a bf16 one
    table = markdown_table(summary, f"{title} on {args.data.name}/{args.split}")
    print(table)
    if summary["mean"].get("missed"):
        print(f"{summary['mean']['missed']} of {summary['mean']['n']} instances had no detection "
              f"(counted as failures)")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        save_summary(summary, args.out / "eval.json")
        write_text_atomic(args.out / "eval.md", table)
        plot_accuracy_curves(summary, list(objects), args.out / "accuracy_vs_threshold.png")
        print(f"wrote {args.out}/eval.json (mean.add_or_adds: mean ADD(-S) {args.k}d [%]), eval.md, "
              f"accuracy_vs_threshold.png")
    if args.bop_csv:
        write_bop_csv(args.bop_csv, ({"scene_id": r.scene_id, "im_id": r.im_id, "obj_id": r.obj_id,
                                      "R": r.R_est, "t": r.t_est} for r in records))
    return 0
