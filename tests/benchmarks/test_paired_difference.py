"""`benchmarks.paired_difference`: the difference is B - A on the same crops, and pairing is what
makes it precise (two models that fail the same crops differ by exactly zero, with zero spread)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.paired_difference import main, paired_difference, passes


def _summary(errors: dict[int, list[float]], diameter: float = 0.1) -> dict:
    per = {f"obj{i}": {"obj_id": i, "diameter_m": diameter} for i in errors}
    acc = np.mean([np.mean(np.asarray(e) < 0.1 * diameter) for e in errors.values()]) * 100
    return {"threshold_k": 0.1, "per_object": per, "errors": {str(i): e for i, e in errors.items()},
            "mean": {"add_or_adds": acc}}


def test_passes_thresholds_each_crop_at_k_times_its_objects_diameter():
    got = passes(_summary({1: [0.005, 0.0099, 0.0101, 0.05]}))
    np.testing.assert_array_equal(got[1], [True, True, False, False])


def test_identical_failures_differ_by_zero_with_no_spread():
    rng = np.random.default_rng(0)
    a = {1: rng.random(300) < 0.5, 2: rng.random(300) < 0.7}
    diff, se, (lo, hi) = paired_difference(a, {i: v.copy() for i, v in a.items()}, draws=200)
    assert diff == 0.0 and se == 0.0 and lo == hi == 0.0


def test_difference_is_b_minus_a_averaged_over_objects():
    a = {1: np.array([True, False, False, False]), 2: np.array([True, True, False, False])}
    b = {1: np.array([True, True, False, False]), 2: np.array([True, True, False, False])}
    diff, se, (lo, hi) = paired_difference(a, b, draws=500)
    assert diff == pytest.approx(12.5)  # object 1: +25 points, object 2: 0
    assert se > 0 and lo <= diff <= hi


def test_different_crops_are_refused_in_one_line(tmp_path, capsys):
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(_summary({1: [0.0, 0.02]})))
    pb.write_text(json.dumps(_summary({1: [0.0, 0.02, 0.0]})))
    with pytest.raises(SystemExit, match="not on the same crops"):
        main([str(pa), str(pb)])
    old = _summary({1: [0.0]})
    del old["per_object"]["obj1"]["diameter_m"]
    pa.write_text(json.dumps(old))
    with pytest.raises(SystemExit, match="run `poselectr eval` again"):
        main([str(pa), str(pa)])
