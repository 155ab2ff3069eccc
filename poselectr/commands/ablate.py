"""`poselectr ablate`: train and evaluate the paper's ablation variants on one data and budget."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "train + evaluate full / cheb / no-attention / no-distill on the same data and budget"

PAPER_NAMES = {"full": "PoseLecTr", "cheb": "PoseLecTr+ (Chebyshev)",
               "no-attention": "PoseLecTr* (no spatial attention)",
               "no-distill": "PoseLecTr# (no distilling)", "softmax": "softmax attention"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path)
    p.add_argument("--split", default="test", help="held-out split to evaluate on")
    p.add_argument("--variants", default="full,cheb,no-attention,no-distill")
    p.add_argument("--preset", default="edge")
    p.add_argument("--out", type=Path, default=Path("runs/ablate"))
    p.add_argument("--minutes", type=float, default=15.0, help="training wall-time per variant")
    p.add_argument("--eval-limit", type=int, default=0, help="evaluate on at most N crops")
    p.add_argument("--resume", action="store_true", help="continue interrupted variants")
    p.add_argument("train_args", nargs=argparse.REMAINDER,
                   help="after --, extra `poselectr train` flags (e.g. -- --lr 5e-4)")


def run(args: argparse.Namespace) -> int:
    from poselectr.cli import main
    from poselectr.commands.evaluate import evaluate_checkpoint
    from runtime.output_paths import write_text_atomic

    extra = [a for a in args.train_args if a != "--"]
    rows = {}
    for variant in [v.strip() for v in args.variants.split(",") if v.strip()]:
        out = args.out / variant
        done = out / "eval.json"
        if not (args.resume and done.is_file()):
            cmd = ["train", "--data", str(args.data), "--preset", args.preset, "--variant", variant,
                   "--out", str(out), "--time-budget", str(args.minutes), *extra]
            if args.resume and (out / "last.pt").is_file():
                cmd.append("--resume")
            print(f"== {variant}: training for up to {args.minutes:g} min")
            rc = main(cmd)
            if rc:
                return rc
            summary = evaluate_checkpoint(out / "last.pt", args.data, args.split,
                                          args.eval_limit)[0]
            write_text_atomic(done, json.dumps(summary["mean"] | {"per_object": summary["per_object"]}))
        rows[variant] = json.loads(done.read_text())
    table = ablation_table(rows)
    print(table)
    write_text_atomic(args.out / "ablation.md", table)
    return 0


def ablation_table(rows: dict[str, dict]) -> str:
    lines = ["| variant | ADD(-S) 0.1d [%] | ADD-S AUC [%] | rot err med [deg] | trans err med [mm] |",
             "|---|---:|---:|---:|---:|"]
    for v, r in rows.items():
        lines.append(f"| {PAPER_NAMES.get(v, v)} | {r['add_or_adds']:.1f} | {r['adds_auc']:.1f} | "
                     f"{r['rot_err_deg_median']:.1f} | {r['trans_err_mm_median']:.1f} |")
    return "\n".join(lines) + "\n"
