"""argparse value types that reject bad numbers when the command line is parsed.

A negative `--limit` or a zero `--batch-size` would otherwise reach numpy or `range()` minutes
into a run and fail there with a traceback; as a `type=` the bad value is a one-line usage error
that names the flag. Torch-free, so the runtime's command line uses them too.
"""

from __future__ import annotations

import argparse
import math

# `runtime.tracking.TrackerConfig.size`'s choices, here so the CLIs offer them without importing
# numpy at startup; the first is the default.
TRACK_SIZES = ("depth", "pose")
# `runtime.test_time_crops.CHOICES`, for the same reason: one crop per box, or a pattern of them
TEST_TIME_CROPS = (1, 4, 5)


# `runtime.openvino_session.OpenVinoSession`'s float precisions, the first the default
PRECISIONS = ("fp32", "bf16")


def add_precision(parser: argparse.ArgumentParser) -> None:
    """`--precision` for the commands that take `--backend`."""
    parser.add_argument("--precision", choices=PRECISIONS, default=PRECISIONS[0],
                        help="what OpenVINO runs the file's float operations in: fp32 (default, the parity "
                             "reference) or bf16 (--backend openvino on CPUs with AVX512_BF16 or AMX: the "
                             "fp32 edge file 0.55-0.64x OpenVINO int8's time at the same accuracy, with more "
                             "drift than int8; docs/BENCHMARKS.md)")


def add_test_time_crops(parser: argparse.ArgumentParser) -> None:
    """`--test-time-crops N` for the commands that decode poses (run, demo, eval, parity)."""
    parser.add_argument("--test-time-crops", type=int, choices=TEST_TIME_CROPS, default=1, metavar="N",
                        help="crops per box whose poses are averaged: 1 (default); 4, the box turned by "
                             "0/90/180/270 deg (the better, with boxes from outside and tracked alike; only "
                             "for models trained on every camera roll, such as the shipped edge model); 5, "
                             "the box and 4 shifts along its diagonals (little gain on tracked boxes). "
                             "N x the crops (docs/RESULTS.md)")


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def positive_int(text: str) -> int:
    """A count >= 1 (batch sizes, frames)."""
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """A count >= 0, where 0 means "all" or "automatic" (limits, threads)."""
    value = _integer(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0 (0: all), got {text!r}")
    return value


def positive_seconds(text: str) -> float:
    """A finite duration > 0 [s]; `inf` or `nan` would make a queue wait fail or never end."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(
            f"expected a finite number of seconds > 0, got {text!r} (to wait longer, give a large number)")
    return value
