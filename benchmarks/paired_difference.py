"""How sure is a difference between two models' ADD(-S) 0.1d? A paired bootstrap over crops.

Two `poselectr eval` runs on the same crops (the same --data, --split, --exclude-selection,
--limit) score the same instances, so their difference is far less noisy than either accuracy;
this resamples each object's crops (with replacement, the same draw for both models) and reports
the mean-over-objects difference B - A with its bootstrap standard error and 95% interval. Use it
before calling one stage better than another: on 600 validation crops a difference needs about
3.3 points to clear two standard errors (docs/RESULTS.md, the seventh stage).

    python -m benchmarks.paired_difference A/eval.json B/eval.json [--draws 2000]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def passes(summary: dict) -> dict[int, np.ndarray]:
    """obj_id -> (n,) bool: each crop's ADD(-S) error within threshold_k x the diameter, from an
    `eval.json` (its per-crop "errors" [m] and each object's "diameter_m")."""
    k = float(summary["threshold_k"])
    out = {}
    for name, p in summary["per_object"].items():
        if "diameter_m" not in p:
            raise ValueError(f"eval.json has no diameter for {name!r}: it predates per-object diameters; "
                             "run `poselectr eval` again")
        out[int(p["obj_id"])] = np.asarray(summary["errors"][str(p["obj_id"])], dtype=np.float64) < k * p["diameter_m"]
    return out


def paired_difference(a: dict[int, np.ndarray], b: dict[int, np.ndarray], draws: int = 2000,
                      seed: int = 0) -> tuple[float, float, tuple[float, float]]:
    """Mean-over-objects accuracy difference B - A [points], its bootstrap SE and 95% interval.

    Args:
        a, b: obj_id -> (n,) per-crop passes of the two models on the same crops, in the same order.

    Raises:
        ValueError: the two do not hold the same objects with the same number of crops.
    """
    if set(a) != set(b) or any(len(a[i]) != len(b[i]) for i in a):
        raise ValueError("the two evaluations are not on the same crops (objects or counts differ); "
                         "run both with the same --data, --split, --exclude-selection and --limit")
    ids = sorted(a)
    rng = np.random.default_rng(seed)
    diff = 100.0 * float(np.mean([b[i].mean() - a[i].mean() for i in ids]))
    boots = np.empty(draws)
    for d in range(draws):
        per = []
        for i in ids:
            j = rng.integers(0, len(a[i]), len(a[i]))
            per.append(b[i][j].mean() - a[i][j].mean())
        boots[d] = 100.0 * np.mean(per)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return diff, float(boots.std()), (float(lo), float(hi))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("a", help="eval.json of model A (the reference)")
    p.add_argument("b", help="eval.json of model B")
    p.add_argument("--draws", type=int, default=2000)
    args = p.parse_args(argv)
    sa, sb = (json.loads(Path(x).read_text()) for x in (args.a, args.b))
    try:
        diff, se, (lo, hi) = paired_difference(passes(sa), passes(sb), args.draws)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    n = sum(len(v) for v in sa["errors"].values())
    print(f"A {sa['mean']['add_or_adds']:.2f}%, B {sb['mean']['add_or_adds']:.2f}% on {n} crops: "
          f"B - A = {diff:+.2f} points, SE {se:.2f}, 95% interval [{lo:+.2f}, {hi:+.2f}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
