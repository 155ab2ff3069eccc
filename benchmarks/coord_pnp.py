"""Would the coordinate head's cells give a better pose than the network's own, by PnP?

The training-only coordinate head (`poselectr.models.coord_head`) predicts, for each cell of a
16x16 grid over the crop, the mean model point the cell sees and whether it sees the object.
GDR-Net and CDPN turn such dense correspondences into a pose by PnP. This measures whether the
head, at cell resolution, is accurate enough for that: per object, the median rotation and
translation errors and the ADD(-S) 0.1d accuracy of the direct pose, of PnP from the visible
cells (>= 0.9 visible; RANSAC from the direct pose, reprojection threshold one cell), and of PnP's rotation with
the direct translation. The rotation error of a symmetric object is not symmetry-corrected.

    python -m benchmarks.coord_pnp --checkpoint runs/edgec/last.pt --data data/synth \\
        [--split train] [--limit 600]

It needs a `last.pt` of a run trained with `--coord-weight` > 0 (best.pt and exported models drop
the head). Held-out crops only: the default split is the validation scenes of an online-trained
model (`train`), never `test`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def cell_centres(box: np.ndarray, grid: int) -> np.ndarray:
    """(grid * grid, 2) frame pixel (u, v) of each cell's centre, row-major (row = v).

    Args:
        box: (3,) square crop box (cx, cy, side) [px], as `geometry.square_box` gives it.
    """
    cx, cy, side = (float(v) for v in box)
    f = (np.arange(grid) + 0.5) / grid
    uu, vv = np.meshgrid(cx - 0.5 * side + side * f, cy - 0.5 * side + side * f)
    return np.stack([uu.reshape(-1), vv.reshape(-1)], axis=1)


def pnp_from_cells(coords: np.ndarray, visible: np.ndarray, box: np.ndarray, K: np.ndarray,
                   R0: np.ndarray, t0: np.ndarray, min_visible: float = 0.9,
                   ) -> tuple[np.ndarray, np.ndarray, int]:
    """A pose from per-cell model coordinates by RANSAC PnP, started from (R0, t0).

    Args:
        coords: (3, g, g) model coordinates each cell sees [m].
        visible: (g, g) visible fraction of each cell (0..1); cells under `min_visible` are unused:
            a cell on the silhouette sees the mean of its visible part, inside its centre, which
            makes the object look larger and so nearer (exact targets of a plate at 0.6 m: 5.7 mm
            too near using cells >= 0.5 visible, 0.6 mm using cells >= 0.9).
        box: (3,) the crop box (cx, cy, side) [px]; K: (3, 3) camera matrix [px].
        R0, t0: (3, 3), (3,) [m] the starting pose, returned unchanged when PnP cannot run.

    Returns:
        R: (3, 3); t: (3,) [m]; the number of inlier cells (0: the starting pose was kept).
    """
    g = coords.shape[-1]
    pts3 = coords.reshape(3, -1).T.astype(np.float64)
    pts2 = cell_centres(box, g)
    sel = visible.reshape(-1) >= min_visible
    if sel.sum() < 6:
        return R0, t0, 0
    rvec = cv2.Rodrigues(np.asarray(R0, dtype=np.float64))[0]
    tvec = np.array(t0, dtype=np.float64).reshape(3, 1)  # a copy: OpenCV refines the guess in place
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        pts3[sel], pts2[sel], np.asarray(K, dtype=np.float64), None, rvec, tvec,
        useExtrinsicGuess=True, iterationsCount=100, reprojectionError=float(box[2]) / g,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or inliers is None or len(inliers) < 6:
        return R0, t0, 0
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3), len(inliers)


def _rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R_est.T @ R_gt) - 1) / 2, -1, 1))))


def pnp_table(checkpoint: Path, data: Path, split: str, limit: int) -> str:
    """One markdown table (see module doc) for `checkpoint` on `limit` crops of `split`."""
    import torch

    from poselectr.checkpoint import load_checkpoint
    from poselectr.evaluate import PoseRecord, batch_crop_geometry, evaluation_set, objects_from_checkpoint
    from poselectr.models import build_model
    from poselectr.models.coord_head import PREFIX, CoordinateHead
    from runtime.errors import PoselectrError
    from runtime.geometry import decode_pose

    ck = load_checkpoint(checkpoint)
    if not any(k.startswith(PREFIX) for k in ck["model"]):
        raise PoselectrError(f"{checkpoint} holds no coordinate head: pass the last.pt of a run "
                             "trained with --coord-weight > 0 (best.pt drops the head)")
    cfg = ck["config_obj"]
    model = build_model(cfg.model)
    model.coord_head = CoordinateHead(cfg.model.dim, cfg.model.num_objects)
    model.load_state_dict(ck["model"])
    model.eval()
    objects = objects_from_checkpoint(ck)
    diameter = np.array([o.diameter for o in objects])
    crops = evaluation_set(data, split, objects, cfg.model.input_size, cfg.model.translation,
                           cfg.model.rotation, limit=limit)
    arms: dict[str, list[PoseRecord]] = {"direct": [], "PnP": [], "PnP rotation, direct translation": []}
    for b in crops.batches(64):
        with torch.inference_mode():
            pose, dense = model(torch.from_numpy(b["image"]), torch.from_numpy(b["obj_index"]),
                                batch_crop_geometry(b), with_coords=True)
        dense = dense.float().numpy()
        R, t = decode_pose(pose.float().numpy(), b["K"], b["box"], cfg.model.translation, cfg.model.rotation)
        for i in range(len(R)):
            coords = dense[i, :3] * diameter[b["obj_index"][i]]
            visible = 1 / (1 + np.exp(-dense[i, 3]))
            Rp, tp, _ = pnp_from_cells(coords, visible, b["box"][i], b["K"][i], R[i], t[i])
            gt = dict(obj_id=int(b["obj_id"][i]), scene_id=int(b["scene_id"][i]), im_id=int(b["im_id"][i]),
                      R_gt=b["R"][i].astype(np.float64), t_gt=b["t"][i].astype(np.float64))
            for name, (Ri, ti) in zip(arms, [(R[i], t[i]), (Rp, tp), (Rp, t[i])]):
                arms[name].append(PoseRecord(R_est=Ri, t_est=ti, **gt))
    scores = {name: crops.score(records) for name, records in arms.items()}
    lines = [f"{checkpoint} ({len(crops)} crops of {data}/{split})", "",
             "| object | n | " + " | ".join(f"{a}: ADD(-S) [%] / rot med [deg] / trans med [mm]" for a in arms) + " |",
             "|---|---:|" + "---|" * len(arms)]
    for o in list(objects) + [None]:
        cells = []
        for name, records in arms.items():
            mine = [r for r in records if o is None or r.obj_id == o.obj_id]
            if not mine:
                break
            acc = scores[name]["mean"] if o is None else scores[name]["per_object"][o.name]
            rot = np.median([_rotation_error_deg(r.R_est, r.R_gt) for r in mine])
            trans = 1000 * np.median([np.linalg.norm(r.t_est - r.t_gt) for r in mine])
            cells.append(f"{acc['add_or_adds']:.1f} / {rot:.1f} / {trans:.1f}")
        if cells:
            name = "**mean**" if o is None else o.name + (" (sym)" if o.symmetric else "")
            n = len(arms["direct"]) if o is None else sum(r.obj_id == o.obj_id for r in arms["direct"])
            lines.append(f"| {name} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--limit", type=int, default=600)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    print(pnp_table(a.checkpoint, a.data, a.split, a.limit))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
