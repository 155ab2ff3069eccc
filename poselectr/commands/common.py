"""Plumbing the torch-side commands share: datasets, objects and points from a BOP root."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from runtime.metadata import ObjectInfo


def add_data_arguments(p: argparse.ArgumentParser, default_split: str = "test") -> None:
    p.add_argument("--data", required=True, type=Path, help="BOP dataset root (models/, splits)")
    p.add_argument("--split", default=default_split, help="split folder to evaluate on")
    p.add_argument("--limit", type=int, default=0, help="use at most N crops (0: all)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--targets", default=None, metavar="FILE",
                   help="BOP targets file selecting the instances (e.g. test_targets_bop19.json; a "
                        "relative name is looked up in --data too); default: every instance >= 10%% visible")
    p.add_argument("--detections", type=Path, default=None, metavar="FILE",
                   help="BOP 2D detection file to crop around (default: the visible ground-truth box, as "
                        "a perfect detector would give); instances without a detection count as misses")


def runtime_objects(reader, obj_ids: list[int]) -> tuple[ObjectInfo, ...]:
    """The model's objects (runtime contract form, metres) in obj_index order."""
    out = []
    for i in obj_ids:
        o = reader.objects[i]
        out.append(ObjectInfo(obj_id=o.obj_id, name=o.name, diameter=float(o.diameter),
                              symmetric=bool(o.symmetric),
                              bbox_min=tuple(float(v) for v in o.min),
                              bbox_size=tuple(float(v) for v in o.size)))
    return tuple(out)


def objects_from_checkpoint(ckpt: dict) -> tuple[ObjectInfo, ...]:
    return tuple(ObjectInfo(**{**o, "bbox_min": tuple(o["bbox_min"]),
                               "bbox_size": tuple(o["bbox_size"])}) for o in ckpt["objects"])


def model_points(reader, obj_ids, n: int = 1000) -> dict[int, np.ndarray]:
    """obj_id -> (n, 3) model points [m] for ADD(-S)."""
    return {i: reader.model_points(i, n=n) for i in obj_ids}


def eval_dataset(root: Path, split: str, obj_ids: list[int], input_size: int, translation: str,
                 limit: int = 0, seed: int = 0, targets: str | Path | None = None,
                 detections: str | Path | None = None):
    """Deterministic evaluation crops (no jitter) of a split; a subset when `limit`.

    Crops are cut around the visible ground-truth box, or around `detections` (a BOP detection
    file); with `targets` (a BOP targets file) exactly its instances are used, however little
    of them is visible, as BOP scores them. Instances the detections miss are in `ds.unmatched`.
    """
    from poselectr.data.dataset import PoseCropDataset

    ds = PoseCropDataset(root, split, input_size=input_size, train=False, translation=translation,
                         object_list=obj_ids, targets=targets, detections=detections,
                         min_visib=0.0 if targets else 0.1)
    if limit and limit < len(ds):
        keep = np.sort(np.random.default_rng(seed).choice(len(ds), size=limit, replace=False))
        ds.instances = [ds.instances[i] for i in keep]
        ds.det_boxes = [ds.det_boxes[i] for i in keep]
        ds.unmatched = []  # a subset's misses cannot be told apart: only whole splits count them
    return ds


def eval_misses(ds) -> dict[int, int]:
    """obj_id -> instances of `eval_dataset`'s split with no detection (scored as failures)."""
    out: dict[int, int] = {}
    for inst in getattr(ds, "unmatched", []):
        out[inst.obj_id] = out.get(inst.obj_id, 0) + 1
    return out
