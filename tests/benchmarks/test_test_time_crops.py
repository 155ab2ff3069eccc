"""`benchmarks.test_time_crops.combine`: per-crop records averaged as the runtime averages them."""

from __future__ import annotations

import numpy as np

from benchmarks.test_time_crops import combine
from poselectr.evaluate import PoseRecord
from runtime.test_time_crops import combine_poses


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_combine_averages_each_crop_over_the_runs():
    def run(deg, scale):
        return [PoseRecord(1, 0, i, _rot_z(deg + i), np.array([0.1, 0.0, 0.5 + i]) * scale, np.eye(3), np.zeros(3))
                for i in range(3)]

    runs = [run(0.0, 1.0), run(20.0, 2.0)]
    out = combine(runs)
    assert [r.im_id for r in out] == [0, 1, 2]
    for i, r in enumerate(out):
        R, t = combine_poses(np.stack([runs[0][i].R_est, runs[1][i].R_est]),
                             np.stack([runs[0][i].t_est, runs[1][i].t_est]), 2)
        np.testing.assert_allclose(r.R_est, _rot_z(10.0 + i), atol=1e-12)
        np.testing.assert_allclose(r.t_est, t[0])
        np.testing.assert_allclose(r.t_est[2], (0.5 + i) * np.sqrt(2.0))  # the geometric mean depth
