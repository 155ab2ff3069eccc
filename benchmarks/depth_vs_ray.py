"""Does a model's depth error follow where the object sits in the frame?

A crop hides its place in the frame, and off the optical axis perspective stretches an object
radially by up to 1/cos of its ray's angle (10% at 25 deg), so a model that reads depth from the
crop alone is biased by the ray's angle. This script runs a checkpoint over the crops of a split
(validation scenes: never the test split for choices) and prints:

1. the mean and median log depth error, log(z_est / z_gt), in bins of the off-axis angle;
2. what a per-object depth correction quadratic in the estimated ray (1, r^2, x^2 - y^2, xy with
   r = (x/z, y/z) of the estimate) would buy: fitted on the crops of even image ids, scored on
   the odd ones (ADD(-S) 0.1d as predicted, corrected, and with the true translation).

Usage: python -m benchmarks.depth_vs_ray --checkpoint poselectr/assets/edge.pt --data data/synth_val
       [--split train] [--limit 2000]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

ANGLE_BINS_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 90.0)


def log_depth_error(records) -> np.ndarray:
    """(N,) log(z_est / z_gt) of PoseRecords (z in metres; unitless)."""
    return np.array([np.log(r.t_est[2] / r.t_gt[2]) for r in records])


def off_axis_deg(t: np.ndarray) -> np.ndarray:
    """(N, 3) translations [m] -> (N,) angles between their rays and the optical axis [deg]."""
    t = np.asarray(t, dtype=np.float64)
    return np.degrees(np.arctan2(np.hypot(t[:, 0], t[:, 1]), t[:, 2]))


def ray_features(t: np.ndarray) -> np.ndarray:
    """(N, 3) translations [m] -> (N, 4) regressors (1, r^2, x^2 - y^2, xy) of the ray r = (x/z, y/z)."""
    x, y = t[:, 0] / t[:, 2], t[:, 1] / t[:, 2]
    return np.stack([np.ones_like(x), x * x + y * y, x * x - y * y, x * y], axis=1)


def held_out_correction(records, fit: np.ndarray) -> np.ndarray:
    """(N,) log depth corrections, one quadratic in the estimated ray per object, least-squares
    fitted on the records where `fit` (N,) is true and applied to all."""
    e = log_depth_error(records)
    X = ray_features(np.array([r.t_est for r in records]))
    ids = np.array([r.obj_id for r in records])
    corr = np.zeros(len(records))
    for i in np.unique(ids):
        m = ids == i
        if (m & fit).sum() < X.shape[1]:
            continue  # too few to fit: left uncorrected
        coef, *_ = np.linalg.lstsq(X[m & fit], e[m & fit], rcond=None)
        corr[m] = X[m] @ coef
    return corr


def corrected(records, corr: np.ndarray) -> list:
    """The records with each estimated translation scaled along its ray by exp(-corr)."""
    return [replace(r, t_est=r.t_est * np.exp(-c)) for r, c in zip(records, corr)]


def main(argv: list[str] | None = None) -> int:
    from benchmarks._split_records import add_split_args, split_records

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_split_args(p, limit=2000)
    a = p.parse_args(argv)
    es, records = split_records(a)
    e = log_depth_error(records)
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
    fit = np.array([r.im_id % 2 == 0 for r in records])
    corr = held_out_correction(records, fit)
    held = [r for r, f in zip(records, fit) if not f]
    ways = {"as predicted": held,
            "ray-corrected depth (fitted on even images)": [r for r, f in zip(corrected(records, corr), fit) if not f],
            "true translation": [replace(r, t_est=r.t_gt) for r in held]}
    print(f"\nodd image ids ({len(held)} crops), ADD(-S) 0.1d [%]; median |log z error| "
          f"{np.median(np.abs(e[~fit])) * 100:.2f}% -> {np.median(np.abs((e - corr)[~fit])) * 100:.2f}% corrected\n")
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
