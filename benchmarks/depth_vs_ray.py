"""Does a model's depth error follow where the object sits in the frame?

A crop hides its place in the frame, and off the optical axis perspective stretches an object
radially by up to 1/cos of its ray's angle (10% at 25 deg), so a model that reads depth from the
crop alone is biased by the ray's angle. This script runs a checkpoint over the crops of a split
(validation scenes: never the test split for choices) and prints:

1. the mean and median log depth error, log(z_est / z_gt), in bins of the off-axis angle;
2. what `poselectr fit-depth`'s per-object correction (log z bias = c0 + c1 |r|^2, r = (x/z, y/z)
   of the estimate; `poselectr.depth_fit`) buys on images it was not fitted on: fitted on the
   even image ids for the odd ones and vice versa (ADD(-S) 0.1d as predicted, corrected, and
   with the true translation).

Usage: python -m benchmarks.depth_vs_ray --checkpoint poselectr/assets/edge.pt --data data/synth_val
       [--split train] [--limit 2000]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

ANGLE_BINS_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 90.0)


def off_axis_deg(t: np.ndarray) -> np.ndarray:
    """(N, 3) translations [m] -> (N,) angles between their rays and the optical axis [deg]."""
    t = np.asarray(t, dtype=np.float64)
    return np.degrees(np.arctan2(np.hypot(t[:, 0], t[:, 1]), t[:, 2]))


def main(argv: list[str] | None = None) -> int:
    from benchmarks._split_records import add_split_args, split_records
    from poselectr import depth_fit

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_split_args(p, limit=2000)
    a = p.parse_args(argv)
    es, records = split_records(a, raw=True)  # the model's own bias, before any fitted correction
    e = depth_fit.log_depth_error([r.t_est for r in records], [r.t_gt for r in records])
    angle = off_axis_deg(np.array([r.t_gt for r in records]))
    print(f"{a.checkpoint} on {a.data}/{a.split}: {len(records)} crops; median |log z error| "
          f"{np.median(np.abs(e)) * 100:.2f}%\n")
    print("| off-axis angle [deg] | crops | mean log z error [%] | median abs [%] |")
    print("|---|---:|---:|---:|")
    bins = ANGLE_BINS_DEG
    for lo, hi in zip(bins[:-1], bins[1:]):
        m = (angle >= lo) & (angle < hi)
        if m.any():
            print(f"| {lo:g}-{hi:g} | {m.sum()} | {e[m].mean() * 100:+.2f} | {np.median(np.abs(e[m])) * 100:.2f} |")
    fixed = depth_fit.cross_fitted(records, es.objects)
    e_fixed = depth_fit.log_depth_error([r.t_est for r in fixed], [r.t_gt for r in records])
    ways = {"as predicted": records, "depth corrected (cross-fitted by image id)": fixed,
            "true translation": [replace(r, t_est=r.t_gt) for r in records]}
    print(f"\nADD(-S) 0.1d [%]; median |log z error| {np.median(np.abs(e)) * 100:.2f}% -> "
          f"{np.median(np.abs(e_fixed)) * 100:.2f}% corrected\n")
    scores = {k: es.score(v) for k, v in ways.items()}
    names = list(next(iter(scores.values()))["per_object"])
    print("| object | " + " | ".join(scores) + " |")
    print("|---|" + "---:|" * len(scores))
    for name in names:
        cells = " | ".join(f"{s['per_object'][name]['add_or_adds']:.1f}" for s in scores.values())
        print(f"| {name} | {cells} |")
    print("| **mean** | " + " | ".join(f"**{s['mean']['add_or_adds']:.1f}**" for s in scores.values()) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
