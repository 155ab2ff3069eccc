"""The off-axis depth correction: fitted per object on validation poses, applied by every decoder.

A crop hides where in the frame it was cut, and off the optical axis perspective stretches an
object radially by up to 1/cos of its ray's angle, so a model that reads depth from the crop
alone is biased by that angle (the shipped edge model: +1.8% within 5 deg of the axis, -0.6% at
20-25 deg; `benchmarks/depth_vs_ray.py`). Per object, log(z_est / z_true) ~= c0 + c1 * |r|^2,
r = (x/z, y/z) of the estimate, is fitted by least squares on validation poses and divided out
by `runtime.geometry.correct_depth`; the coefficients travel in `ObjectInfo.depth_correction`
(checkpoint and model file), so PyTorch evaluation, the exported file and the runtime agree.
Ray terms beyond |r|^2 (x^2 - y^2, xy, x, y) and a log-depth term bought nothing on held-out
validation images; they are left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from runtime.geometry import correct_depth
from runtime.metadata import ObjectInfo, depth_coefficients

MAX_ABS_LOG_ERROR = 0.1  # crops whose depth is off by more (~10%) are failures, not the bias
MIN_CROPS = 20


def log_depth_error(t_est: np.ndarray, t_gt: np.ndarray) -> np.ndarray:
    """(N,) log(z_est / z_gt) of (N, 3) translations [m] (unitless)."""
    return np.log(np.asarray(t_est, np.float64)[:, 2] / np.asarray(t_gt, np.float64)[:, 2])


def ray_regressors(t: np.ndarray) -> np.ndarray:
    """(N, 3) translations [m] -> (N, 2) regressors (1, |r|^2), r = (x/z, y/z)."""
    t = np.asarray(t, np.float64)
    return np.stack([np.ones(len(t)), (t[:, 0] ** 2 + t[:, 1] ** 2) / t[:, 2] ** 2], axis=1)


def fit_coefficients(t_est: np.ndarray, t_gt: np.ndarray,
                     max_abs_log_error: float = MAX_ABS_LOG_ERROR,
                     min_crops: int = MIN_CROPS) -> tuple[float, float] | None:
    """(c0, c1) of `correct_depth` from one object's estimated and true translations (N, 3) [m],
    least squares over the crops whose depth is within `max_abs_log_error`; None when fewer than
    `min_crops` are."""
    e = log_depth_error(t_est, t_gt)
    keep = np.abs(e) < max_abs_log_error
    if keep.sum() < min_crops:
        return None
    coef, *_ = np.linalg.lstsq(ray_regressors(t_est)[keep], e[keep], rcond=None)
    return float(coef[0]), float(coef[1])


def fit_objects(records: Sequence, objects: Sequence[ObjectInfo],
                mask: np.ndarray | None = None, **kw) -> tuple[ObjectInfo, ...]:
    """`objects` with `depth_correction` fitted on the uncorrected `records` (PoseRecords, or
    where `mask` (N,) is true); an object with too few crops gets none (see `fit_coefficients`)."""
    ids = np.array([r.obj_id for r in records])
    T = np.array([r.t_est for r in records]).reshape(-1, 3)
    G = np.array([r.t_gt for r in records]).reshape(-1, 3)
    mask = np.ones(len(records), bool) if mask is None else np.asarray(mask, bool)
    out = []
    for o in objects:
        m = (ids == o.obj_id) & mask
        c = fit_coefficients(T[m], G[m], **kw) if m.any() else None
        out.append(replace(o, depth_correction=c or ()))
    return tuple(out)


def apply(records: Sequence, objects: Sequence[ObjectInfo]) -> list:
    """The records with their translations corrected by the objects' `depth_correction`."""
    if not records:
        return []
    T = np.array([r.t_est for r in records])
    T = correct_depth(T, depth_coefficients(objects, [r.obj_id for r in records]))
    return [replace(r, t_est=t) for r, t in zip(records, T)]


def cross_fitted(records: Sequence, objects: Sequence[ObjectInfo], fit=None, correct=None, **kw) -> list:
    """The records corrected by a fit that never saw their image: fitted on the even image ids
    for the odd ones and on the odd for the even (a held-out estimate on a validation root).
    `fit(records, objects, mask, **kw)` and `correct(records, objects)` default to this module's
    `fit_objects` and `apply` (`poselectr.box_refinement` passes its own)."""
    fit, correct = fit or fit_objects, correct or apply
    even = np.array([r.im_id % 2 == 0 for r in records])
    out = list(records)
    for fold in (even, ~even):
        fitted = fit(records, objects, fold, **kw)
        idx = np.flatnonzero(~fold)
        for i, r in zip(idx, correct([records[i] for i in idx], fitted)):
            out[i] = r
    return out
