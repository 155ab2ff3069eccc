"""Which test-time crops? Turned and shifted crops of each box, alone and averaged, on
validation crops (the measurement behind `--test-time-crops 4`, docs/RESULTS.md).

Each variant crops every box of the split once: the nominal square shifted by (dx, dy) of its
side and its content turned by an angle about the centre (`runtime.geometry.crop_matrix`); its
poses are decoded and turned back (`runtime.test_time_crops.unturn`'s rotation about the crop's
ray). Sets of variants are then averaged as the runtime averages them (`combine_poses`), and
the box refinement and the paint check run once on the mean, on the nominal crop, as in
`poselectr eval --test-time-crops N`. Prints ADD(-S) 0.1d of each variant and set, with the
even / odd image-id halves.

    python -m benchmarks.turned_crops --checkpoint poselectr/assets/edge.pt --data data/synth_val \\
        [--limit 3000] [--angles 0,45,-45,90,-90,135,-135,180]

Held-out crops only: the default split is the validation scenes (`train` of data/synth_val),
never `test`, since the variant set is a choice.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

SHIFTS = ((0.06, 0.06), (-0.06, -0.06), (0.06, -0.06), (-0.06, 0.06))
# the sets scored, as (angle [deg], dx, dy) of their variants
SETS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "5 shifts (--test-time-crops 5)": ((0, 0, 0), *((0, dx, dy) for dx, dy in SHIFTS)),
    "turns 0, +-45": ((0, 0, 0), (45, 0, 0), (-45, 0, 0)),
    "turns 0, +-90": ((0, 0, 0), (90, 0, 0), (-90, 0, 0)),
    "turns 0, +-45, +-90": ((0, 0, 0), (45, 0, 0), (-45, 0, 0), (90, 0, 0), (-90, 0, 0)),
    "4 turns 0, 90, 180, 270 (--test-time-crops 4)": ((0, 0, 0), (90, 0, 0), (180, 0, 0), (-90, 0, 0)),
    "4 turns + 45": ((0, 0, 0), (90, 0, 0), (180, 0, 0), (-90, 0, 0), (45, 0, 0)),
    "4 turns + 4 shifts": ((0, 0, 0), (90, 0, 0), (180, 0, 0), (-90, 0, 0), *((0, dx, dy) for dx, dy in SHIFTS)),
    "8 turns (45-deg steps)": tuple((a, 0, 0) for a in (0, 45, 90, 135, 180, -135, -90, -45)),
}


def _decode_variant(es, predictor, angle: float, shift: tuple[float, float], keep_images: bool):
    """(R (N, 3, 3), t (N, 3) [m] in the frame's camera, per-batch fields) of one variant."""
    import cv2

    import poselectr.data.dataset as dataset_module
    from poselectr.evaluate import _np
    from runtime.geometry import crop_geometry, crop_matrix, decode_pose, rotation_about_ray
    from runtime.metadata import depth_coefficients

    plain = dataset_module.runtime_crop

    def turned_crop(img, box, size):  # the dataset's crop, shifted and turned
        sq = np.array(box, np.float64)
        sq[:2] += np.array(shift) * sq[2]
        M = crop_matrix(sq, size, np.deg2rad(angle))
        return cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)

    dataset_module.runtime_crop = turned_crop
    Rs, ts, fields = [], [], []
    try:
        for b in es.batches(64):
            image, index, K, box, ids = (_np(b[k]) for k in ("image", "obj_index", "K", "box", "obj_id"))
            sq = box.astype(np.float64).copy()
            sq[:, :2] += np.array(shift) * sq[:, 2:3]
            out = predictor(image.astype(np.float32), index.astype(np.int64), crop_geometry(K, sq))
            R, t = decode_pose(out, K, sq, es.translation, es.rotation, depth_coefficients(es.objects, ids))
            Qt = np.swapaxes(rotation_about_ray(K.astype(np.float64), sq[:, :2], np.deg2rad(angle)), 1, 2)
            Rs.append(Qt @ R)
            ts.append((Qt @ t[..., None])[..., 0])
            keys = ("obj_id", "scene_id", "im_id", "R", "t", "K", "det_box", "frame_size", "box")
            fields.append({k: _np(b[k]) for k in keys + (("image",) if keep_images else ())})
    finally:
        dataset_module.runtime_crop = plain
    return np.concatenate(Rs), np.concatenate(ts), fields


def _records(es, R, t, nominal_fields):
    """PoseRecords of mean poses (N, ...) after the box refinement and the paint check."""
    from poselectr.evaluate import PoseRecord
    from runtime.box_fit import refine_batch
    from runtime.paint_check import resolve_batch

    out, o = [], 0
    for b in nominal_fields:
        m = len(b["obj_id"])
        Rb, tb = R[o:o + m].copy(), t[o:o + m].copy()
        o += m
        tb, _ = refine_batch(Rb, tb, b["obj_id"], b["K"], b["det_box"], es.objects, b["frame_size"])
        Rb, _ = resolve_batch(Rb, tb, b["obj_id"], b["image"], b["K"], b["box"], es.objects)
        out += [PoseRecord(obj_id=int(b["obj_id"][i]), scene_id=int(b["scene_id"][i]), im_id=int(b["im_id"][i]),
                           R_est=Rb[i], t_est=tb[i], R_gt=b["R"][i].astype(np.float64),
                           t_gt=b["t"][i].astype(np.float64), K=b["K"][i].astype(np.float64))
                for i in range(m)]
    return out


def main(argv: list[str] | None = None) -> int:
    from benchmarks._split_records import add_split_args, split_set
    from runtime.test_time_crops import combine_poses

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_split_args(p, limit=3000)
    a = p.parse_args(argv)
    es, predictor = split_set(a)
    variants = sorted({v for s in SETS.values() for v in s}, key=lambda v: (v != (0, 0, 0), v))
    decoded, nominal = {}, None
    for v in variants:
        R, t, fields = _decode_variant(es, predictor, v[0], (v[1], v[2]), keep_images=v == (0, 0, 0))
        decoded[v] = (R, t)
        nominal = fields if v == (0, 0, 0) else nominal
        print(f"decoded turn {v[0]:+g} deg, shift ({v[1]:+g}, {v[2]:+g})", file=sys.stderr, flush=True)

    def row(name, members):
        n = len(members)
        R = np.stack([decoded[v][0] for v in members], axis=1).reshape(-1, 3, 3)
        t = np.stack([decoded[v][1] for v in members], axis=1).reshape(-1, 3)
        recs = _records(es, *combine_poses(R, t, n), nominal)
        halves = [es.score([r for r in recs if r.im_id % 2 == k])["mean"]["add_or_adds"] for k in (0, 1)]
        print(f"| {name} | {n} | {es.score(recs)['mean']['add_or_adds']:.2f} | {halves[0]:.2f} | {halves[1]:.2f} |")

    print(f"{a.checkpoint} on {a.data}/{a.split}: {len(es)} crops, ADD(-S) 0.1d [%]\n")
    print("| crops | n | mean | even im_id | odd im_id |\n|---|---:|---:|---:|---:|")
    for v in variants:
        row(f"turn {v[0]:+g} deg, shift ({v[1]:+g}, {v[2]:+g}) alone", [v])
    for name, members in SETS.items():
        row(name, list(members))
    return 0


if __name__ == "__main__":
    sys.exit(main())
