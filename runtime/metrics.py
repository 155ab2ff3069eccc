"""Pose metrics in numpy, bop_toolkit style: plain functions, one pose each, any length unit.

ADD = mean_x ||(R x + t) - (R^ x + t^)||; ADD-S (BOP's "adi") = mean over ground-truth points of
the distance to the nearest estimated point. A pose is correct when its error is <= k * d (BOP's
inclusive threshold), d the object diameter; symmetric objects use ADD-S.

Torch-free and in runtime/ so that every layer (evaluation, export parity, viz) scores poses with
the same code. numpy is the only requirement: ADD-S uses scipy's k-d tree when scipy is installed
(the train extra has it) and an exact brute-force search otherwise (the device install).
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

# Bounded working set for the exact nearest-neighbour search: (chunk, m) distances at a time.
_NN_CHUNK_ELEMENTS = 4_000_000


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(m, 3) points -> R x + t, (m, 3); t: (3,) or (3, 1)."""
    return np.asarray(points, np.float64) @ np.asarray(R, np.float64).T + np.reshape(t, (1, 3))


def add(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
        points: np.ndarray) -> float:
    """ADD error: mean distance between corresponding transformed model points.

    Args:
        R_est, R_gt: (3, 3); t_est, t_gt: (3,) in the unit of `points`; points: (m, 3).
    """
    diff = transform(points, R_est, t_est) - transform(points, R_gt, t_gt)
    return float(np.linalg.norm(diff, axis=1).mean())


def add_s(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray,
          points: np.ndarray) -> float:
    """ADD-S error: for each ground-truth point, the distance to the nearest estimated point.

    As bop_toolkit's adi: a k-d tree (`scipy.spatial.cKDTree`) on the estimated points, queried
    with the ground-truth points. Without scipy (not in the device install) an exact brute-force
    search gives the same value, its memory bounded by chunking the (m, m) distance matrix.

    Args:
        R_est, R_gt: (3, 3); t_est, t_gt: (3,) in the unit of `points`; points: (m, 3).
    """
    est = transform(points, R_est, t_est)
    gt = transform(points, R_gt, t_gt)
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # the device install: the exact search below
        pass
    else:
        return float(cKDTree(est).query(gt, k=1)[0].mean())
    est_sq = (est * est).sum(axis=1)
    chunk = max(1, _NN_CHUNK_ELEMENTS // max(len(est), 1))
    total = 0.0
    for start in range(0, len(gt), chunk):
        g = gt[start:start + chunk]
        d2 = (g * g).sum(axis=1)[:, None] + est_sq[None, :] - 2.0 * g @ est.T
        # the expanded square picks the nearest point; the distance itself comes from the
        # difference, since the square's cancellation leaves ~1e-8 where points coincide
        total += np.linalg.norm(g - est[d2.argmin(axis=1)], axis=1).sum()
    return float(total / len(gt))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est R_gt^T [deg] (BOP's re)."""
    cos = (np.trace(np.asarray(R_est) @ np.asarray(R_gt).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """||t_est - t_gt|| in the unit of the inputs (BOP's te)."""
    return float(np.linalg.norm(np.reshape(t_est, 3) - np.reshape(t_gt, 3)))


def pose_error(R_est, t_est, R_gt, t_gt, points, symmetric: bool) -> float:
    """ADD-S for symmetric objects, ADD otherwise (the paper's ADD(-S))."""
    return (add_s if symmetric else add)(R_est, t_est, R_gt, t_gt, points)


def accuracy(errors: Sequence[float] | np.ndarray, diameter: float, k: float = 0.1) -> float:
    """Fraction of errors <= k * diameter (inclusive, as BOP). Empty -> nan."""
    e = np.asarray(errors, dtype=np.float64)
    return float(np.mean(e <= k * diameter)) if e.size else float("nan")


def auc(errors: Sequence[float] | np.ndarray, max_threshold: float = 0.1, steps: int = 1000) -> float:
    """Area under the accuracy-threshold curve for thresholds in [0, max_threshold], normalized
    to [0, 1] (YCB-V convention: ADD-S AUC up to 10 cm, with errors in metres)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    if e.size == 0:
        return float("nan")
    thresholds = np.linspace(0.0, max_threshold, steps + 1)
    acc = np.searchsorted(e, thresholds, side="right") / e.size
    trapezoid = getattr(np, "trapezoid", None) or np.trapz  # noqa: NPY201  (numpy < 2: the device floor is 1.24)
    return float(trapezoid(acc, thresholds) / max_threshold)


def write_bop_csv(path: str | Path, rows: Iterable[dict]) -> None:
    """BOP results CSV: scene_id,im_id,obj_id,score,R,t,time with R row-major and t in mm.

    Each row: scene_id, im_id, obj_id, score, R (3, 3), t (3,) [m], time [s] (-1 if unknown).
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene_id", "im_id", "obj_id", "score", "R", "t", "time"])
        for r in rows:
            R = " ".join(f"{v:.6f}" for v in np.reshape(r["R"], 9))
            t = " ".join(f"{v * 1000.0:.4f}" for v in np.reshape(r["t"], 3))
            w.writerow([r["scene_id"], r["im_id"], r["obj_id"], f"{r.get('score', 1.0):.4f}", R,
                        t, f"{r.get('time', -1.0):.4f}"])
    tmp.replace(path)
