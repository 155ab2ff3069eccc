"""What limits a model's ADD(-S): its rotation or its translation. Scores each crop three ways:
as predicted, with the true rotation (only the translation's error left), and with the true
translation (only the rotation's), per object. Then, for the asymmetric objects, the rotation
errors binned, and the share of the larger ones (> 20 deg) whose residual rotation R_gt^T R_est
turns about one of the model's own axes (within 26 deg): a spin about an axis of near-symmetry.

Runs a checkpoint over the crops of a split (validation scenes, to choose what to work on; never
the test split for choices) and prints ADD(-S) 0.1d for each of the three, per object and mean.

Usage: python -m benchmarks.error_budget --checkpoint poselectr/assets/edge.pt --data data/synth
       [--split train] [--limit 0]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

ANGLE_BINS_DEG = (0.0, 10.0, 45.0, 135.0, 180.01)


def residual_axis_angle(R_gt: np.ndarray, R_est: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis (3,) in the model frame, unit, sign-free up to 180 deg, and angle [deg] of R_gt^T R_est."""
    from runtime.metrics import rotation_error_deg

    d = R_gt.T @ R_est
    angle = rotation_error_deg(R_est, R_gt)  # the angle of R_gt^T R_est too: the same trace
    w = np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    if np.linalg.norm(w) > 1e-3:
        return w / np.linalg.norm(w), angle
    vals, vecs = np.linalg.eigh((d + d.T) / 2.0)  # near 0 or 180 deg the skew part vanishes
    return vecs[:, int(np.argmax(vals))], angle


def main(argv: list[str] | None = None) -> int:
    from benchmarks._split_records import add_split_args, split_records

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_split_args(p, limit=0)
    a = p.parse_args(argv)
    es, records = split_records(a)
    ways = {
        "as predicted": es.score(records),
        "true rotation (translation's error only)": es.score([replace(r, R_est=r.R_gt) for r in records]),
        "true translation (rotation's error only)": es.score([replace(r, t_est=r.t_gt) for r in records]),
    }
    names = list(next(iter(ways.values()))["per_object"])
    print(f"{a.checkpoint} on {a.data}/{a.split}: {len(records)} crops, ADD(-S) 0.1d [%]\n")
    print("| object | " + " | ".join(ways) + " |")
    print("|---|" + "---:|" * len(ways))
    for name in names:
        print(f"| {name} | " + " | ".join(f"{w['per_object'][name]['add_or_adds']:.1f}" for w in ways.values()) + " |")
    print("| **mean** | " + " | ".join(f"**{w['mean']['add_or_adds']:.1f}**" for w in ways.values()) + " |")
    print_rotation_bins(records, next(iter(ways.values()))["per_object"])
    return 0


def print_rotation_bins(records, per_object: dict) -> None:
    """Rotation-error bins of the asymmetric objects and the axes their large errors turn about."""
    bins = ANGLE_BINS_DEG
    print("\n| object | " + " | ".join(f"{bins[i]:g}-{min(bins[i + 1], 180):g} deg" for i in range(len(bins) - 1))
          + " | errors > 20 deg about model x / y / z |")
    print("|---|" + "---:|" * len(bins))
    for name, row in per_object.items():
        if row["symmetric"]:
            continue
        pairs = [residual_axis_angle(r.R_gt, r.R_est) for r in records if r.obj_id == row["obj_id"]]
        if not pairs:
            continue
        axes, angles = zip(*pairs)
        angles, axes = np.array(angles), np.abs(np.array(axes))
        share = np.histogram(angles, bins)[0] / len(angles) * 100
        big = axes[angles > 20.0]
        about = " / ".join(f"{(big[:, k] > 0.9).mean() * 100:.0f}%" for k in range(3)) if len(big) else "-"
        print(f"| {name} | " + " | ".join(f"{v:.0f}%" for v in share) + f" | {about} |")


if __name__ == "__main__":
    sys.exit(main())
