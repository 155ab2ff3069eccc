"""The parity suite: PyTorch vs ONNX fp32 vs int8 on the same held-out crops.

Per backend: ADD(-S) 0.1d accuracy per object and overall and its change against PyTorch; per
exported backend, the pose drift against the PyTorch pose: ADD between the two poses [mm]
(mean, p95, max), rotation drift [deg] and translation drift [mm]. Gates turn it into a check
users can put in their own CI.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from poselectr.evaluate import PoseRecord, Predictor, predict, score, with_progress
from runtime import metrics


@dataclass
class Gates:
    max_add_drop: float | None = None  # accuracy points, any exported backend vs PyTorch
    max_drift_mm: float | None = None  # mean ADD drift of the fp32 ONNX backend [mm]
    drift_int8: bool = False  # the drift gate also binds int8 backends (cross-platform parity)


def drift(reference: list[PoseRecord], other: list[PoseRecord],
          points: dict[int, np.ndarray]) -> dict:
    """Pose drift of `other` against `reference` (same instances, same order)."""
    rows = {}
    by_obj: dict[int, list[tuple[float, float, float]]] = {}
    for a, b in zip(reference, other, strict=True):
        if (a.obj_id, a.scene_id, a.im_id) != (b.obj_id, b.scene_id, b.im_id):
            raise ValueError("parity backends saw different instances")
        by_obj.setdefault(a.obj_id, []).append((
            metrics.add(b.R_est, b.t_est, a.R_est, a.t_est, points[a.obj_id]) * 1000.0,
            metrics.rotation_error_deg(b.R_est, a.R_est),
            metrics.translation_error(b.t_est, a.t_est) * 1000.0,
        ))
    every = [v for vs in by_obj.values() for v in vs]
    for key, vals in [*by_obj.items(), ("all", every)]:
        arr = np.array(vals).reshape(-1, 3)
        rows[str(key)] = {
            "add_mm_mean": float(arr[:, 0].mean()), "add_mm_p95": float(np.percentile(arr[:, 0], 95)),
            "add_mm_max": float(arr[:, 0].max()), "rot_deg_mean": float(arr[:, 1].mean()),
            "rot_deg_max": float(arr[:, 1].max()), "trans_mm_mean": float(arr[:, 2].mean()),
            "trans_mm_max": float(arr[:, 2].max()), "n": len(arr),
        }
    return rows


def flips(reference: dict, other: dict, objects, k: float = 0.1) -> dict:
    """Crops that cross the ADD(-S) k*d threshold between two backends, and what that says.

    A mean accuracy change is the net of crops lost (right under `reference`, wrong under
    `other`) and gained (the reverse). With a few millimetres of drift both happen near the
    threshold, so on a few hundred crops the net moves by a point or two by chance: the paired
    95% interval (per object a difference of paired proportions, the mean over objects as the
    accuracy is) says whether a change is resolved by this many crops.

    Args:
        reference, other: `poselectr.evaluate.score` summaries of the same instances, same order.
        objects: the model's objects (diameters [m]).

    Returns:
        {"lost": crops, "gained": crops, "change_ci95": [low, high] accuracy points}.
    """
    diam = {o.obj_id: o.diameter for o in objects}
    lost = gained = 0
    diffs, variances = [], []  # per object: net change, variance of it (fractions)
    for obj_id, e_ref in reference["errors"].items():
        a = np.asarray(e_ref) < k * diam[obj_id]
        b = np.asarray(other["errors"][obj_id]) < k * diam[obj_id]
        n = max(len(a), 1)
        n_lost, n_gained = int(np.sum(a & ~b)), int(np.sum(~a & b))
        lost, gained = lost + n_lost, gained + n_gained
        diffs.append((n_gained - n_lost) / n)
        variances.append(((n_lost + n_gained) / n - diffs[-1] ** 2) / n)
    m = max(len(diffs), 1)
    change = 100.0 * float(np.sum(diffs)) / m
    half = 100.0 * 1.96 * float(np.sqrt(np.sum(variances))) / m
    return {"lost": lost, "gained": gained, "change_ci95": [change - half, change + half]}


def run_parity(backends: dict[str, Predictor], batches_fn, translation: str, objects,
               points: dict[int, np.ndarray], gates: Gates, rotation: str = "egocentric",
               progress_total: int = 0) -> dict:
    """Run every backend on the same crops; the first backend is the reference (PyTorch).

    Args:
        backends: name -> predictor, reference first.
        batches_fn: () -> iterable of dataset batches (called once per backend).
        translation: the model's translation mode; rotation: its rotation mode.
        objects: the model's objects; points: obj_id -> (m, 3) model points [m].
        progress_total: the crops `batches_fn` yields, for a progress bar per backend on stderr
            (0: none).
    """
    names = list(backends)
    records = {n: predict(backends[n], with_progress(batches_fn(), progress_total, f"parity {n}")
                          if progress_total else batches_fn(), translation, rotation, objects) for n in names}
    summaries = {n: score(records[n], objects, points) for n in names}
    ref = names[0]
    report: dict = {"reference": ref, "backends": {}, "gates": {}, "passed": True}
    for n in names:
        entry = {"accuracy": {k: v["add_or_adds"] for k, v in summaries[n]["per_object"].items()},
                 "mean_accuracy": summaries[n]["mean"]["add_or_adds"]}
        entry["accuracy_change"] = entry["mean_accuracy"] - summaries[ref]["mean"]["add_or_adds"]
        if n != ref:
            entry["drift"] = drift(records[ref], records[n], points)
            entry["flips"] = flips(summaries[ref], summaries[n], objects)
        report["backends"][n] = entry
    for n in names[1:]:
        e = report["backends"][n]
        if gates.max_add_drop is not None:
            ok = -e["accuracy_change"] <= gates.max_add_drop
            report["gates"][f"{n}: accuracy drop <= {gates.max_add_drop} pts"] = ok
            report["passed"] &= ok
        # the drift gate binds exact float kernels; int8 rows, and bf16 ones, only where asked
        if gates.max_drift_mm is not None and (gates.drift_int8 or not ("int8" in n or "bf16" in n)):
            ok = e["drift"]["all"]["add_mm_mean"] <= gates.max_drift_mm
            report["gates"][f"{n}: mean ADD drift <= {gates.max_drift_mm} mm"] = ok
            report["passed"] &= ok
    report["n"] = len(records[ref])
    return report


def parity_markdown(report: dict) -> str:
    names = list(report["backends"])
    objs = list(report["backends"][names[0]]["accuracy"])
    lines = ["| object | " + " | ".join(f"{n} ADD(-S) [%]" for n in names) + " |",
             "|---|" + "---:|" * len(names)]
    for o in objs:
        lines.append(f"| {o} | " + " | ".join(
            f"{report['backends'][n]['accuracy'][o]:.1f}" for n in names) + " |")
    lines.append("| **mean** | " + " | ".join(
        f"{report['backends'][n]['mean_accuracy']:.1f} ({report['backends'][n]['accuracy_change']:+.1f})"
        for n in names) + " |")
    lines += ["", "| backend vs " + report["reference"] + " | ADD drift mean [mm] | p95 [mm] | "
              "max [mm] | rot drift mean [deg] | trans drift mean [mm] |", "|---|---:|---:|---:|---:|---:|"]
    for n in names[1:]:
        d = report["backends"][n]["drift"]["all"]
        lines.append(f"| {n} | {d['add_mm_mean']:.4f} | {d['add_mm_p95']:.4f} | {d['add_mm_max']:.4f}"
                     f" | {d['rot_deg_mean']:.4f} | {d['trans_mm_mean']:.4f} |")
    lines.append("")
    for n in names[1:]:
        f = report["backends"][n].get("flips")
        if f:
            lo, hi = f["change_ci95"]
            lines.append(f"- {n}: {f['lost']} crops lost, {f['gained']} gained against "
                         f"{report['reference']}; accuracy change 95% interval [{lo:+.1f}, {hi:+.1f}] points")
    if report["gates"]:
        lines += ["", *[f"- {'PASS' if ok else 'FAIL'}: {g}" for g, ok in report["gates"].items()]]
    return "\n".join(lines) + "\n"


def save_report(report: dict, out_prefix: Path, markdown: str | None = None) -> None:
    """OUT.json and OUT.md (`parity_markdown` unless `markdown` is given), each atomically."""
    from runtime.output_paths import write_text_atomic

    write_text_atomic(out_prefix.with_suffix(".json"), json.dumps(report, indent=1))
    write_text_atomic(out_prefix.with_suffix(".md"), parity_markdown(report) if markdown is None else markdown)
