"""`poselectr parity`: PyTorch vs ONNX fp32 vs int8 on held-out crops, with CI gates."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "compare PyTorch, ONNX fp32 and int8 poses on held-out crops; non-zero exit if a gate fails"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from poselectr.commands.common import add_data_arguments

    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--onnx", required=True, type=Path)
    p.add_argument("--int8", type=Path, action="append", default=[],
                   help="int8 model(s) to compare (repeatable, e.g. one per calibration method)")
    add_data_arguments(p)
    p.add_argument("--max-add-drop", type=float, default=None, help="gate: accuracy points")
    p.add_argument("--max-drift-mm", type=float, default=None, help="gate: fp32 mean ADD drift")
    p.add_argument("--out", type=Path, default=Path("parity"), help="writes OUT.json and OUT.md")
    p.add_argument("--threads", type=int, default=2)


def parity(checkpoint: Path, onnx: Path, int8: list[Path], data: Path, split: str, limit: int,
           gates, threads: int = 2, batch_size: int = 64) -> dict:
    import torch

    from export.parity import run_parity
    from poselectr.checkpoint import model_from_checkpoint
    from poselectr.commands.common import eval_dataset, model_points, objects_from_checkpoint
    from poselectr.train import iterate, torch_predictor
    from runtime.errors import PoselectrError
    from runtime.session import PoseSession

    torch.set_num_threads(threads)
    model, cfg, ckpt = model_from_checkpoint(checkpoint)
    objects = objects_from_checkpoint(ckpt)
    backends = {"pytorch": torch_predictor(model)}
    for name, path in [("onnx_fp32", onnx)] + [(f"onnx_int8:{p.name}", p) for p in int8]:
        sess = PoseSession(path, threads=threads)
        if [o.obj_id for o in sess.metadata.objects] != [o.obj_id for o in objects]:
            raise PoselectrError(f"{path} was exported for other objects than {checkpoint}")
        if sess.metadata.rotation != cfg.model.rotation:
            raise PoselectrError(f"{path} decodes {sess.metadata.rotation} rotations but {checkpoint} "
                                 f"predicts {cfg.model.rotation} ones; re-export it from the checkpoint")
        backends[name] = sess.infer
    ids = [o.obj_id for o in objects]
    ds = eval_dataset(data, split, ids, cfg.model.input_size, cfg.model.translation, limit)
    return run_parity(backends, lambda: iterate(ds, batch_size), cfg.model.translation,
                      list(objects), model_points(ds.reader, ids), gates, cfg.model.rotation)


def run(args: argparse.Namespace) -> int:
    from export.parity import Gates, parity_markdown, save_report

    report = parity(args.checkpoint, args.onnx, args.int8, args.data, args.split, args.limit,
                    Gates(args.max_add_drop, args.max_drift_mm), args.threads, args.batch_size)
    print(parity_markdown(report))
    save_report(report, args.out)
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.md')}")
    return 0 if report["passed"] else 1
