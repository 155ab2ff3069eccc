"""`poselectr eval`: per-object ADD(-S) 0.1d accuracy table, JSON, markdown, curve PNG, BOP CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "evaluate a checkpoint on a BOP split: ADD(-S) accuracy per object, errors, AUC"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from poselectr.commands.common import add_data_arguments

    p.add_argument("--checkpoint", required=True, type=Path)
    add_data_arguments(p)
    p.add_argument("--out", type=Path, default=None, help="folder for eval.json/.md/.png")
    p.add_argument("--k", type=float, default=0.1, help="threshold as a fraction of the diameter")
    p.add_argument("--bop-csv", type=Path, help="also write BOP results CSV here")
    p.add_argument("--threads", type=int, default=2)


def evaluate_checkpoint(checkpoint: Path, data: Path, split: str, limit: int = 0,
                        batch_size: int = 64, k: float = 0.1):
    """(summary, records, objects) of a checkpoint on a split (fp32 PyTorch)."""
    from poselectr.checkpoint import model_from_checkpoint
    from poselectr.commands.common import eval_dataset, model_points, objects_from_checkpoint
    from poselectr.evaluate import predict, score
    from poselectr.train import iterate, torch_predictor

    model, cfg, ckpt = model_from_checkpoint(checkpoint)
    objects = objects_from_checkpoint(ckpt)
    ids = [o.obj_id for o in objects]
    ds = eval_dataset(data, split, ids, cfg.model.input_size, cfg.model.translation, limit)
    records = predict(torch_predictor(model), iterate(ds, batch_size), cfg.model.translation,
                      cfg.model.rotation)
    return score(records, list(objects), model_points(ds.reader, ids), k), records, objects, cfg


def run(args: argparse.Namespace) -> int:
    import torch

    from poselectr.evaluate import markdown_table, plot_accuracy_curves, save_summary
    from poselectr.metrics import write_bop_csv

    torch.set_num_threads(args.threads)
    summary, records, objects, cfg = evaluate_checkpoint(args.checkpoint, args.data, args.split,
                                                         args.limit, args.batch_size, args.k)
    table = markdown_table(summary, f"{cfg.preset}/{cfg.variant} on {args.data.name}/{args.split}")
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        save_summary(summary, args.out / "eval.json")
        (args.out / "eval.md").write_text(table)
        plot_accuracy_curves(summary, list(objects), args.out / "accuracy_vs_threshold.png")
        print(f"wrote {args.out}/eval.json, eval.md, accuracy_vs_threshold.png")
    if args.bop_csv:
        write_bop_csv(args.bop_csv, ({"scene_id": r.scene_id, "im_id": r.im_id, "obj_id": r.obj_id,
                                      "R": r.R_est, "t": r.t_est} for r in records))
    return 0
