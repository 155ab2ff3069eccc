"""The dataset arguments the scoring commands (eval, parity) share: a BOP root, split, selection."""

from __future__ import annotations

import argparse
from pathlib import Path

from runtime.arg_types import non_negative_int, positive_int


def add_data_arguments(p: argparse.ArgumentParser, default_split: str = "test") -> None:
    p.add_argument("--data", required=True, type=Path, help="BOP dataset root (models/, splits)")
    p.add_argument("--split", default=default_split, help="split folder to evaluate on")
    p.add_argument("--limit", type=non_negative_int, default=0, help="use at most N crops (0: all)")
    p.add_argument("--batch-size", type=positive_int, default=64,
                   help="instances per inference batch (default 64; with --test-time-crops N, N crops each)")
    p.add_argument("--targets", default=None, metavar="FILE",
                   help="BOP targets file selecting the instances (e.g. test_targets_bop19.json; a "
                        "relative name is looked up in --data too); default: every instance >= 10%% visible")
    p.add_argument("--detections", type=Path, default=None, metavar="FILE",
                   help="BOP 2D detection file to crop around (default: the visible ground-truth box, as "
                        "a perfect detector would give); instances without a detection count as misses")
