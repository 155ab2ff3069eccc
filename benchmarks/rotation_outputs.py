"""What a checkpoint's rotation outputs look like, per object, on validation crops.

For each object: the mean singular values of the raw 3x3 rotation output (a network that is
sure of a rotation outputs ~(1, 1, 1); one hedging between look-alike poses shrinks towards
rank 1, and SVD then makes an arbitrary rotation of it), how often its determinant is
negative (SVD must flip an axis), and the rotation error of the decoded rotation [deg]:
median, share under 20 deg and over 150 deg (a half-turn look-alike). The rotation error of a
symmetric object is not corrected for its symmetry: read its rows for the singular values only.

    python -m benchmarks.rotation_outputs --checkpoint runs/edge/best.pt --data data/synth \\
        [--split train] [--limit 600] [--checkpoint OTHER.pt ...]

Several checkpoints are measured on the same crops, one table each. Held-out crops only: the
default split is the validation scenes of an online-trained model (`train`), never `test`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def rotation_table(checkpoint: Path, data: Path, split: str, limit: int) -> str:
    """One markdown table (see module doc) for `checkpoint` on `limit` crops of `split`."""
    import torch

    from poselectr.checkpoint import model_from_checkpoint
    from poselectr.evaluate import batch_crop_geometry, evaluation_set, objects_from_checkpoint
    from runtime.geometry import encode_rotation, project_to_so3

    model, cfg, ck = model_from_checkpoint(checkpoint)
    objects = ck["objects"]
    crops = evaluation_set(data, split, objects_from_checkpoint(ck), cfg.model.input_size,
                           cfg.model.translation, cfg.model.rotation, limit=limit)
    rows: dict[int, list[tuple[np.ndarray, float, float]]] = {}
    for b in crops.batches(64):
        with torch.inference_mode():
            out = model(torch.from_numpy(b["image"]), torch.from_numpy(b["obj_index"]),
                        batch_crop_geometry(b)).float().numpy()
        M = out[:, :9].reshape(-1, 3, 3).astype(np.float64)
        target = encode_rotation(b["R"].astype(np.float64), b["t"].astype(np.float64), cfg.model.rotation)
        R = project_to_so3(M)
        cos = (np.trace(np.transpose(R, (0, 2, 1)) @ target, axis1=1, axis2=2) - 1) / 2
        err = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        sv = np.linalg.svd(M, compute_uv=False)
        for i, obj_id in enumerate(b["obj_id"]):
            rows.setdefault(int(obj_id), []).append((sv[i], float(np.linalg.det(M[i])), float(err[i])))
    lines = [f"{checkpoint} ({len(crops)} crops of {data}/{split}, rotation {cfg.model.rotation})", "",
             "| object | n | singular values (mean) | det < 0 [%] | rot err median [deg] | < 20 deg [%] "
             "| > 150 deg [%] |",
             "|---|---:|---|---:|---:|---:|---:|"]
    for o in objects:
        r = rows.get(o["obj_id"], [])
        if not r:
            continue
        sv = np.mean([x[0] for x in r], axis=0)
        err = np.array([x[2] for x in r])
        neg = 100 * np.mean([x[1] < 0 for x in r])
        name = o["name"] + (" (sym)" if o["symmetric"] else "")
        lines.append(f"| {name} | {len(r)} | {sv[0]:.2f} / {sv[1]:.2f} / {sv[2]:.2f} | {neg:.0f} | "
                     f"{np.median(err):.1f} | {100 * np.mean(err < 20):.0f} | {100 * np.mean(err > 150):.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, action="append", required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--limit", type=int, default=600)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    for ck in a.checkpoint:
        print(rotation_table(ck, a.data, a.split, a.limit), end="\n\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
