"""Would several crops of one detection give a better pose than one crop? Test-time augmentation
and a second pass, measured on validation crops.

Depth is read off the object's apparent size in the crop. If part of that error belongs to the
crop (where the box happens to cut, at which sub-cell phase the object sits) rather than to the
object, then poses from several boxes of one detection, averaged, are better than any one of
them; and a second pass, cropped around where the first pass put the object, sees the object as
training saw it most often. This runs a checkpoint over the crops of a split once per box
variant (the nominal box scaled and shifted by a fixed pattern) and scores each variant alone and
their combinations:

- "mean": translations averaged in (x/z, y/z, log z), rotations by the chordal mean (the nearest
  rotation to the sum of the matrices), as `runtime.test_time_crops.combine_poses` (the
  runtime's `--test-time-crops`) averages them;
- "recentre": a second pass whose box is centred on the first pass's projected centre (same side).

    python -m benchmarks.test_time_crops --checkpoint poselectr/assets/edge.pt --data data/synth \\
        [--split train] [--limit 0]

Held-out crops only: the default split is the validation scenes of an online-trained model
(`train`), never `test`, since the variant set is a choice.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

from runtime.geometry import project_points
from runtime.test_time_crops import combine_poses

# (scale of the box side, x shift, y shift as fractions of the side): the nominal box first
VARIANTS: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.0), (0.9, 0.0, 0.0), (1.1, 0.0, 0.0),
    (1.0, 0.06, 0.06), (1.0, -0.06, -0.06), (1.0, 0.06, -0.06), (1.0, -0.06, 0.06),
)


def run_with_boxes(es, predictor, box_fn) -> list:
    """Records of `predictor` on `es` with every crop box passed through box_fn(i, box)."""
    ds = es.dataset
    nominal = ds.crop_box
    ds.crop_box = lambda i, rng=None: box_fn(i, nominal(i, rng))
    try:
        return es.predict(predictor)
    finally:
        ds.crop_box = nominal


def combine(runs: list[list]) -> list:
    """Per-crop mean pose over several runs of the same crops (`runtime.test_time_crops`'s)."""
    n = len(runs)
    groups = list(zip(*runs, strict=True))
    R, t = combine_poses(np.array([[r.R_est for r in g] for g in groups]).reshape(-1, 3, 3),
                         np.array([[r.t_est for r in g] for g in groups]).reshape(-1, 3), n)
    return [replace(g[0], R_est=R[i], t_est=t[i]) for i, g in enumerate(groups)]


def main(argv: list[str] | None = None) -> int:
    from benchmarks._split_records import add_split_args, split_set

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_split_args(p, limit=0)
    a = p.parse_args(argv)
    es, predictor = split_set(a)

    runs = []
    for s, dx, dy in VARIANTS:
        def box_fn(i, box, s=s, dx=dx, dy=dy):
            b = np.array(box, dtype=np.float64)
            b[:2] += np.array([dx, dy]) * b[2]
            b[2] *= s
            return b
        runs.append(run_with_boxes(es, predictor, box_fn))

    first = runs[0]

    def recentre(i, box):
        b = np.array(box, dtype=np.float64)
        b[:2] = project_points(np.zeros((1, 3)), np.eye(3), first[i].t_est, es.dataset.instances[i].K)[0]
        return b
    second = run_with_boxes(es, predictor, recentre)

    rows = [(f"box x{s:g}, shift ({dx:+g}, {dy:+g})", r) for (s, dx, dy), r in zip(VARIANTS, runs, strict=True)]
    rows += [
        ("mean of the 3 scales", combine(runs[:3])),
        ("mean of the 4 shifts + nominal", combine([runs[0], *runs[3:]])),
        (f"mean of all {len(runs)}", combine(runs)),
        ("recentre (2nd pass)", second),
        ("mean of 1st and 2nd pass", combine([first, second])),
    ]
    print(f"{a.checkpoint} on {a.data}/{a.split}: {len(first)} crops, ADD(-S) 0.1d [%], "
          "median |z error| [mm]\n")
    print("| crops | mean ADD(-S) | true rotation | median abs z error [mm] |")
    print("|---|---:|---:|---:|")
    for name, recs in rows:
        dz = np.median([abs(r.t_est[2] - r.t_gt[2]) for r in recs]) * 1000
        tr = es.score([replace(r, R_est=r.R_gt) for r in recs])["mean"]["add_or_adds"]
        print(f"| {name} | {es.score(recs)['mean']['add_or_adds']:.1f} | {tr:.1f} | {dz:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
