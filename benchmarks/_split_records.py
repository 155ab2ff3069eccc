"""Shared by the validation-analysis scripts: a checkpoint's decoded poses on a BOP split."""

from __future__ import annotations

import argparse


def add_split_args(p: argparse.ArgumentParser, limit: int) -> None:
    """--checkpoint, --data, --split (default: the validation scenes), --limit, --threads."""
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="BOP root")
    p.add_argument("--split", default="train", help="default: train (the validation scenes of an online run)")
    p.add_argument("--limit", type=int, default=limit, help="a fixed random subset of crops (0: all)")
    p.add_argument("--threads", type=int, default=2)


def split_set(a: argparse.Namespace, raw: bool = False):
    """(evaluation set of `a.data`/`a.split`, the predictor of `a.checkpoint`); `raw`: decoded
    without the checkpoint's depth correction (`poselectr fit-depth`), as the model predicts."""
    from dataclasses import replace

    import torch

    from poselectr.checkpoint import model_from_checkpoint
    from poselectr.evaluate import evaluation_set, objects_from_checkpoint, torch_predictor

    torch.set_num_threads(a.threads)
    model, cfg, ck = model_from_checkpoint(a.checkpoint)
    objects = objects_from_checkpoint(ck)
    if raw:
        objects = tuple(replace(o, depth_correction=()) for o in objects)
    es = evaluation_set(a.data, a.split, objects, cfg.model.input_size,
                        cfg.model.translation, cfg.model.rotation, limit=a.limit, seed=0)
    return es, torch_predictor(model)


def split_records(a: argparse.Namespace, raw: bool = False):
    """(evaluation set, its PoseRecords) of `a.checkpoint` on `a.data`/`a.split` (`raw`: see
    `split_set`)."""
    es, predictor = split_set(a, raw)
    return es, es.predict(predictor)
