"""Evaluation: run any predictor over object crops, decode poses, score ADD(-S) per object.

Backend-agnostic on purpose: a predictor is any `fn(images (B,3,S,S) float32, obj_index (B,)
int64) -> (B, 12) float32`, so PyTorch, ONNX fp32 and int8 are scored by the same code (the
parity suite relies on this). Units: metres in, millimetres in the printed tables.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from poselectr import metrics
from runtime.geometry import decode_pose
from runtime.metadata import ObjectInfo

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class PoseRecord:
    """One evaluated instance. R: (3, 3); t: (3,) [m]."""

    obj_id: int
    scene_id: int
    im_id: int
    R_est: np.ndarray
    t_est: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray


def predict(predictor: Predictor, batches: Iterable[dict], translation: str,
            rotation: str = "egocentric") -> list[PoseRecord]:
    """Run `predictor` over batches of dataset items and decode the poses.

    Args:
        predictor: see module doc.
        batches: dicts with `image` (B,3,S,S), `obj_index` (B,), `obj_id` (B,), `K` (B,3,3),
            `box` (B,3) [px], `R` (B,3,3), `t` (B,3) [m], `scene_id`, `im_id` (B,); numpy or
            torch (converted with np.asarray).
        translation: the model's translation mode.
        rotation: the model's rotation mode.
    """
    records: list[PoseRecord] = []
    for b in batches:
        out = predictor(_np(b["image"]).astype(np.float32), _np(b["obj_index"]).astype(np.int64))
        R, t = decode_pose(out, _np(b["K"]), _np(b["box"]), translation, rotation)
        for i in range(len(R)):
            records.append(PoseRecord(
                obj_id=int(_np(b["obj_id"])[i]), scene_id=int(_np(b["scene_id"])[i]),
                im_id=int(_np(b["im_id"])[i]), R_est=R[i], t_est=t[i],
                R_gt=_np(b["R"])[i].astype(np.float64), t_gt=_np(b["t"])[i].astype(np.float64),
            ))
    return records


def score(records: list[PoseRecord], objects: list[ObjectInfo], points: dict[int, np.ndarray],
          k: float = 0.1, misses: dict[int, int] | None = None) -> dict:
    """ADD(-S) accuracy at k * d per object and mean, plus error statistics.

    Args:
        records: decoded poses.
        objects: the model's objects (diameter [m], symmetric).
        points: obj_id -> (m, 3) model points [m].
        k: threshold as a fraction of the diameter.
        misses: obj_id -> instances without an estimate (no detection): they count as failures
            in the accuracies and in `n`, as BOP counts them; error medians are over estimates.

    Returns:
        {"per_object": {name: {...}}, "mean": {...}, "errors": {obj_id: [ADD(-S) m]}} with
        accuracies in percent, rotation errors in degrees, translation errors in mm; "errors"
        holds the estimates' errors only, each object's "missed" the instances without one.
    """
    by_id = {o.obj_id: o for o in objects}
    per: dict[str, dict] = {}
    errors: dict[int, list[float]] = {}
    misses = {int(i): int(n) for i, n in (misses or {}).items() if n > 0}
    unknown = sorted(set(misses) - set(by_id))
    if unknown:
        raise ValueError(f"misses for objects {unknown} the model does not know")
    for obj_id in sorted({r.obj_id for r in records} | set(misses)):
        o = by_id[obj_id]
        rs = [r for r in records if r.obj_id == obj_id]
        pts = points[obj_id]
        missed = np.full(misses.get(obj_id, 0), np.inf)  # no estimate: never within any threshold
        e_add = np.array([metrics.add(r.R_est, r.t_est, r.R_gt, r.t_gt, pts) for r in rs] + list(missed))
        e_adds = np.array([metrics.add_s(r.R_est, r.t_est, r.R_gt, r.t_gt, pts) for r in rs] + list(missed))
        e = e_adds if o.symmetric else e_add
        errors[obj_id] = e[: len(rs)].tolist()  # the estimates' errors; misses are in "missed"
        re = np.array([metrics.rotation_error_deg(r.R_est, r.R_gt) for r in rs] or [np.nan])
        te = np.array([metrics.translation_error(r.t_est, r.t_gt) for r in rs] or [np.nan]) * 1000.0
        finite = e[np.isfinite(e)]
        per[o.name] = {
            "obj_id": obj_id, "symmetric": o.symmetric, "n": len(e), "missed": len(missed),
            "add_or_adds": 100 * metrics.accuracy(e, o.diameter, k),
            "add": 100 * metrics.accuracy(e_add, o.diameter, k),
            "add_s": 100 * metrics.accuracy(e_adds, o.diameter, k),
            "adds_auc": 100 * metrics.auc(e_adds),
            "rot_err_deg_median": float(np.median(re)),
            "trans_err_mm_median": float(np.median(te)),
            "add_err_mm_median": float(np.median(finite) * 1000.0) if len(finite) else float("nan"),
        }
    keys = ["add_or_adds", "add", "add_s", "adds_auc", "rot_err_deg_median", "trans_err_mm_median",
            "add_err_mm_median"]
    mean = {key: float(np.mean([p[key] for p in per.values()])) if per else float("nan")
            for key in keys}
    mean["n"] = len(records) + sum(misses.values())
    mean["missed"] = sum(misses.values())
    return {"per_object": per, "mean": mean, "errors": errors, "threshold_k": k}


def markdown_table(summary: dict, title: str = "") -> str:
    """The paper-shaped table: one row per object, ADD(-S) 0.1d accuracy and errors."""
    k = summary.get("threshold_k", 0.1)
    lines = [f"### {title}", ""] if title else []
    lines += [
        f"| object | n | ADD(-S) {k}d [%] | ADD [%] | ADD-S [%] | ADD-S AUC [%] | rot err med [deg] "
        "| trans err med [mm] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    rows = list(summary["per_object"].items()) + [("**mean**", summary["mean"])]
    for name, p in rows:
        sym = " (sym)" if p.get("symmetric") else ""
        lines.append(
            f"| {name}{sym} | {p['n']} | {p['add_or_adds']:.1f} | {p['add']:.1f} | {p['add_s']:.1f}"
            f" | {p['adds_auc']:.1f} | {p['rot_err_deg_median']:.1f} | "
            f"{p['trans_err_mm_median']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot_accuracy_curves(summary: dict, objects: list[ObjectInfo], path: str | Path) -> None:
    """PNG of ADD(-S) accuracy vs threshold (fraction of the diameter), one line per object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_id = {o.obj_id: o for o in objects}
    missed = {p["obj_id"]: p.get("missed", 0) for p in summary["per_object"].values()}
    ks = np.linspace(0, 0.3, 121)
    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=110)
    curves = []
    for obj_id, errs in summary["errors"].items():
        o = by_id[int(obj_id)]
        errs = list(errs) + [np.inf] * missed.get(int(obj_id), 0)
        acc = [100 * metrics.accuracy(errs, o.diameter, k) for k in ks]
        curves.append(acc)
        ax.plot(ks, acc, lw=1.2, label=o.name + (" (ADD-S)" if o.symmetric else ""))
    if curves:
        ax.plot(ks, np.mean(curves, axis=0), "k--", lw=2, label="mean")
    ax.axvline(summary.get("threshold_k", 0.1), color="grey", lw=0.8)
    ax.set_xlabel("threshold [fraction of object diameter]")
    ax.set_ylabel("ADD(-S) accuracy [%]")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_summary(summary: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(summary, indent=1))


def _np(x) -> np.ndarray:
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)
