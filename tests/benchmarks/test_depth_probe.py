"""`benchmarks.depth_probe`: its error is the median relative depth error, and its fitting reads
a depth that the features do carry (a probe that cannot would blame the features wrongly)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from benchmarks.depth_probe import fit_depth, relative_depth_error


def test_relative_depth_error_is_the_median_absolute_ratio_in_percent():
    assert np.isclose(relative_depth_error(np.array([1.01, 0.97, 2.0]), np.array([1.0, 1.0, 2.0])), 1.0)


def _split(rng: np.random.Generator, n: int, readable: bool) -> dict[str, np.ndarray]:
    f = rng.normal(size=(n, 8)).astype(np.float16)
    z = np.exp(0.2 * f[:, 0].astype(np.float64)) if readable else np.exp(0.2 * rng.normal(size=n))
    target = np.zeros((n, 12), np.float32)
    target[:, 11] = z
    return {"F": f, "T": target, "O": np.zeros(n, np.int64)}


def _fit(readable: bool) -> float:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    train, val = _split(rng, 2048, readable), _split(rng, 512, readable)
    head = nn.Sequential(nn.Linear(8, 32), nn.GELU(), nn.Linear(32, 1))
    return fit_depth(head, lambda h, f, o: h(f).gather(1, o[:, None])[:, 0], train, val,
                     epochs=10, lr=3e-3, label="probe")


def test_fit_reads_a_depth_the_features_carry_and_not_one_they_do_not():
    # log z is 0.2 x the first feature: readable to well under 1%; independent noise of the same
    # spread: no better than the median guess (~13%)
    assert _fit(readable=True) < 1.0
    assert _fit(readable=False) > 8.0


def test_bad_head_specs_are_one_line_errors(capsys):
    import pytest

    from benchmarks.depth_probe import main

    for bad in (["--widths", "256x"], ["--widths", "0x2"], ["--epochs", "0"]):
        with pytest.raises(SystemExit):
            main(["--checkpoint", "x.pt", "--data", "d", *bad])
        err = capsys.readouterr().err
        assert "--widths" in err or "positive" in err
