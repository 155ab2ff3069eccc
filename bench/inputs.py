"""What the benchmark feeds the models besides its timing inputs: the runtime metadata of a
checkpoint, random smooth crops normalized as the runtime does (calibration and held-out
stand-ins when no dataset is given), and the held-out BOP crops of `--data`. The scripts in
benchmarks/ reuse them."""

from __future__ import annotations

from pathlib import Path


def metadata_from_checkpoint(cfg, ckpt: dict):
    """The runtime metadata for a checkpoint, as `poselectr export` writes it."""
    from poselectr.checkpoint import camera_roll_of, model_metadata
    from poselectr.evaluate import objects_from_checkpoint
    from runtime.errors import PoselectrError

    if not ckpt.get("objects"):
        raise PoselectrError("the checkpoint lists no objects; it cannot be exported for the runtime")
    return model_metadata(cfg, objects_from_checkpoint(ckpt), camera_roll=camera_roll_of(ckpt))


def random_crops(meta, n: int, seed: int = 0):
    """(n, 3, S, S) float32: smooth random 8-bit images through the runtime's Normalizer."""
    import cv2
    import numpy as np

    from runtime.preprocess import Normalizer

    rng = np.random.default_rng(seed)
    S = meta.input_size
    crops = np.empty((n, S, S, 3), np.uint8)
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (S, S, 3), dtype=np.uint8), (0, 0),
                               float(rng.uniform(1.0, 4.0))).astype(np.float32)
        # stretch back to the full 8-bit range the blur narrowed, as photographs span it
        lo, hi = img.min(), img.max()
        crops[i] = np.clip((img - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)
    return Normalizer(meta)(crops)


def held_out_batches(data: str, cfg, meta, split: str = "test", limit: int | None = None,
                   batch_size: int = 64):
    """(batches_fn, points) over the crops `poselectr eval` scores (`poselectr.evaluate.
    evaluation_set`: ground-truth boxes, no jitter, a seeded subset when `limit`): batches_fn()
    yields dicts with image (B,3,S,S), obj_index, obj_id, K, box, R, t, scene_id, im_id; points
    maps obj_id -> (m, 3) model points [m]."""
    from poselectr.evaluate import evaluation_set

    crops = evaluation_set(Path(data), split, meta.objects, cfg.model.input_size, cfg.model.translation,
                     cfg.model.rotation, limit=limit or 0)
    return (lambda: crops.batches(batch_size)), crops.points
