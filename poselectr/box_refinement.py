"""The box refinement's parameters, fitted per object on validation poses (`runtime.box_fit`).

Each object's `ObjectInfo.box_fit` is (weight, log_bias): the fit's weight in the blend with the
network's translation, and the median log(z_fit / z_true) of its box fits, which a box of
rasterised pixels leaves (a sampled or decimated hull misses the silhouette's extremes; a thin
tip covers no pixel centre). The weight is one number for every object, chosen on validation
crops (`DEFAULT_WEIGHT`); the bias is fitted per object, on the crops the network already had
within `MAX_ABS_LOG_ERROR`, as the depth correction is (`poselectr.depth_fit`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from runtime.box_fit import refine_batch
from runtime.metadata import ObjectInfo

# the fit's share of the blend: chosen on the even image ids of 3,000 validation crops of the
# shipped edge model (data/synth_val), and held on the odd ones (docs/RESULTS.md)
DEFAULT_WEIGHT = 0.25
MAX_ABS_LOG_ERROR = 0.1
MIN_CROPS = 20


def box_fits(records: Sequence, objects: Sequence[ObjectInfo]) -> np.ndarray:
    """(N, 3) box fits [m] of decoded `records` (PoseRecords with K, det_box and frame_size),
    before blending and bias; NaN where there is none (no box, no outline, no pair of sides)."""
    fits = np.full((len(records), 3), np.nan)
    rows = [i for i, r in enumerate(records) if r.det_box is not None and r.K is not None]
    if not rows:
        return fits
    sel = [records[i] for i in rows]
    plain = tuple(replace(o, box_fit=()) for o in objects)  # the fit itself, never blended
    _, f = refine_batch(np.array([r.R_est for r in sel]), np.array([r.t_est for r in sel]),
                        np.array([r.obj_id for r in sel]), np.array([r.K for r in sel]),
                        np.array([r.det_box for r in sel]), plain,
                        np.array([r.frame_size for r in sel]), fit_unrefined=True)
    fits[rows] = f
    return fits


def fit_objects(records: Sequence, objects: Sequence[ObjectInfo], mask: np.ndarray | None = None,
                weight: float = DEFAULT_WEIGHT, max_abs_log_error: float = MAX_ABS_LOG_ERROR,
                min_crops: int = MIN_CROPS) -> tuple[ObjectInfo, ...]:
    """`objects` with `box_fit` = (weight, log_bias) fitted on `records` (where `mask` (N,) is
    true); objects without an outline, or with fewer than `min_crops` fits within
    `max_abs_log_error` of the truth, get none."""
    fits = box_fits(records, objects)
    ids = np.array([r.obj_id for r in records])
    z_gt = np.array([r.t_gt[2] for r in records])
    with np.errstate(invalid="ignore"):
        e = np.log(fits[:, 2] / z_gt)
    ok = np.isfinite(e) & (np.abs(e) < max_abs_log_error)
    if mask is not None:
        ok &= np.asarray(mask, bool)
    out = []
    for o in objects:
        m = ok & (ids == o.obj_id)
        fitted = o.outline and m.sum() >= min_crops
        out.append(replace(o, box_fit=(float(weight), float(np.median(e[m]))) if fitted else ()))
    return tuple(out)


def apply(records: Sequence, objects: Sequence[ObjectInfo]) -> list:
    """The records with their translations refined by the objects' `box_fit`."""
    fits = box_fits(records, objects)
    by_id = {o.obj_id: o.box_fit for o in objects}
    out = []
    for r, f in zip(records, fits):
        c = by_id.get(r.obj_id)
        if c and np.all(np.isfinite(f)):
            r = replace(r, t_est=(1.0 - c[0]) * r.t_est + c[0] * f * np.exp(-c[1]))
        out.append(r)
    return out


def cross_fitted(records: Sequence, objects: Sequence[ObjectInfo], **kw) -> list:
    """The records refined by a fit that never saw their image (`poselectr.depth_fit.cross_fitted`)."""
    from poselectr import depth_fit

    return depth_fit.cross_fitted(records, objects, fit_objects, apply, **kw)
