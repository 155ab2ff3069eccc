"""What limits a model's ADD(-S): its rotation or its translation. Scores each crop three ways:
as predicted, with the true rotation (only the translation's error left), and with the true
translation (only the rotation's), per object.

Runs a checkpoint over the crops of a split (validation scenes, to choose what to work on; never
the test split for choices) and prints ADD(-S) 0.1d for each of the three, per object and mean.

Usage: python -m benchmarks.error_budget --checkpoint poselectr/assets/edge.pt --data data/synth
       [--split train] [--limit 0]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace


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
    return 0


if __name__ == "__main__":
    sys.exit(main())
