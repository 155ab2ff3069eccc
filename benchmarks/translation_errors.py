"""Where a model's translation error lies: per axis, by visible fraction and by distance.

Runs a checkpoint over the crops of a split (validation scenes, to choose what to work on; never
the test split for choices) and prints the median absolute error of x, y and z [mm], z relative
to the distance [%], and the ADD(-S) 0.1d accuracy, overall and per bin.

Usage: python -m benchmarks.translation_errors --checkpoint poselectr/assets/lmo.pt --data data/lmo
       [--split train] [--limit 300]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

VISIBILITY_BINS = ((0.0, 0.5), (0.5, 0.8), (0.8, 1.01))
DEPTH_BINS = ((0.0, 0.6), (0.6, 0.9), (0.9, 1.2), (1.2, 10.0))  # [m]


def main(argv: list[str] | None = None) -> int:
    from benchmarks._split_records import add_split_args, split_records

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_split_args(p, limit=300)
    a = p.parse_args(argv)
    es, records = split_records(a)
    err = np.stack([r.t_est - r.t_gt for r in records]) * 1000.0  # (N, 3) [mm]
    z = np.array([r.t_gt[2] for r in records])  # [m]
    vis = np.array([inst.visib_fract for inst in es.dataset.instances])
    summary = es.score(records)
    print(f"{a.checkpoint} on {a.data}/{a.split}: {len(records)} crops, ADD(-S) 0.1d "
          f"{summary['mean']['add_or_adds']:.1f}%\n")
    print("| crops | n | median abs x [mm] | y [mm] | z [mm] | z / distance [%] |")
    print("|---|---:|---:|---:|---:|---:|")

    def row(label: str, keep: np.ndarray) -> None:
        if not keep.any():
            return
        e = np.abs(err[keep])
        x, y, dz = np.median(e, axis=0)
        rel = 100.0 * np.median(e[:, 2] / (z[keep] * 1000.0))
        print(f"| {label} | {int(keep.sum())} | {x:.1f} | {y:.1f} | {dz:.1f} | {rel:.1f} |")

    row("all", np.ones(len(records), bool))
    for lo, hi in VISIBILITY_BINS:
        row(f"visible {lo:.0%}-{min(hi, 1.0):.0%}", (vis >= lo) & (vis < hi))
    for lo, hi in DEPTH_BINS:
        row(f"distance {lo:.1f}-{hi:.1f} m" if hi < 10 else f"distance >= {lo:.1f} m", (z >= lo) & (z < hi))
    return 0


if __name__ == "__main__":
    sys.exit(main())
