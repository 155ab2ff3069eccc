"""Evaluation, the one recipe: crops of a BOP split, any predictor, ADD(-S) per object.

Backend-agnostic on purpose: a predictor is any `fn(images (B,3,S,S) float32, obj_index (B,)
int64, geometry (B, 3) float32) -> (B, 12) float32` (geometry: each crop's
`runtime.geometry.crop_geometry`, which only models trained with `--crop-geometry` read). So PyTorch
(`torch_predictor`), ONNX Runtime and OpenVINO sessions (`runtime.session.open_session(...).infer`),
fp32 or int8, are scored by the same code: `evaluation_set(...)` cuts the crops once,
`.evaluate(predictor)` scores one model on them, and `eval`, `parity`, `export`'s accuracy loop,
training's validation and `bench` all use it.
Units: metres in, millimetres in the printed tables.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime import metrics
from runtime.box_fit import refine_batch
from runtime.errors import PoselectrError
from runtime.geometry import crop_geometry, decode_pose
from runtime.metadata import ObjectInfo, depth_coefficients
from runtime.paint_check import resolve_batch
from runtime.test_time_crops import combine_poses, unturn

Predictor = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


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
    # what the box refinement (`runtime.box_fit`) reads, so it can be fitted after the fact:
    # K (3, 3) [px], the detection box (x, y, w, h) [px] and the frame's (W, H) [px]
    K: np.ndarray | None = None
    det_box: np.ndarray | None = None
    frame_size: np.ndarray | None = None


@dataclass
class EvaluationSet:
    """Deterministic crops of a BOP split and what scoring them needs.

    Attributes:
        dataset: the crops (`poselectr.data.dataset.PoseCropDataset`, no jitter).
        objects: the model's objects (metres), obj_index order.
        points: obj_id -> (m, 3) model points [m] of the objects the split holds.
        misses: obj_id -> instances with no detection (scored as failures; whole splits only).
        translation, rotation: the model's output encodings.
    """

    dataset: Any
    objects: tuple[ObjectInfo, ...]
    points: dict[int, np.ndarray]
    misses: dict[int, int]
    translation: str
    rotation: str

    def __len__(self) -> int:
        return len(self.dataset)

    def batches(self, batch_size: int = 64, limit: int = 0) -> Iterator[dict]:
        """Batches of numpy arrays over the crops, in order (the first `limit` when given)."""
        return iterate(self.dataset, batch_size, limit)

    def predict(self, predictor: Predictor, batch_size: int = 64, progress: str = "") -> list[PoseRecord]:
        """Decoded poses of `predictor` on every crop; `progress`: the label of a progress bar
        on stderr (none when empty)."""
        batches = self.batches(batch_size)
        return predict(predictor, with_progress(batches, len(self), progress) if progress else batches,
                       self.translation, self.rotation, self.objects)

    def score(self, records: list[PoseRecord], k: float = 0.1) -> dict:
        """`score` of decoded poses against this split (see there for the summary's keys)."""
        return score(records, list(self.objects), self.points, k, self.misses)

    def evaluate(self, predictor: Predictor, batch_size: int = 64,
                 k: float = 0.1, progress: str = "") -> tuple[dict, list[PoseRecord]]:
        """(summary, records) of one model on this split (`progress`: see `predict`)."""
        records = self.predict(predictor, batch_size, progress)
        return self.score(records, k), records


def evaluation_set(data: str | Path, split: str, objects: Iterable[ObjectInfo], input_size: int,
                   translation: str, rotation: str, *, limit: int = 0, seed: int = 0,
                   exclude_selection: int = 0, targets: str | Path | None = None,
                   detections: str | Path | None = None, n_points: int = 1000,
                   test_time_crops: int = 1) -> EvaluationSet:
    """The crops of a split of the BOP root `data` for a model of `objects`.

    Crops are cut around the visible ground-truth box (instances >= 10% visible), or around
    `detections` (a BOP detection file; instances it misses count as failures); with `targets`
    (a BOP targets file) exactly its instances are used, however little of them is visible, as
    BOP scores them. `limit` keeps a fixed random subset (`seed`), whose misses are not counted.
    `exclude_selection` first drops the crops `poselectr train --val-limit exclude_selection`
    validated on when this split was its validation split (an online run's: the whole `train`
    split), so a checkpoint chosen by its best epoch on them is scored on crops that did not
    choose it. `test_time_crops` N > 1 decodes each instance from N crops, their poses averaged
    (`runtime.test_time_crops`) before the box refinement and the paint check.

    Raises:
        PoselectrError: none of the model's objects is in the dataset; `exclude_selection` leaves
            no crop.
    """
    from poselectr.data.dataset import PoseCropDataset, fixed_subset

    objects = tuple(objects)
    ids = [o.obj_id for o in objects]
    ds = PoseCropDataset(Path(data), split, input_size=input_size, train=False,
                         translation=translation, object_list=ids, targets=targets,
                         detections=detections, min_visib=0.0 if targets else 0.1,
                         test_time_crops=test_time_crops)
    present = [i for i in ids if i in ds.reader.objects]
    if not present:
        raise PoselectrError(f"none of the model's objects {ids} is in {data}/models/models_info.json "
                             f"(ids {ds.reader.obj_ids}); evaluate on the dataset it was trained for")
    misses: dict[int, int] = {}
    if exclude_selection:
        if exclude_selection >= len(ds):
            raise PoselectrError(
                f"--exclude-selection {exclude_selection} leaves no crop of the {len(ds)} in {data}/{split}: "
                f"give the --val-limit of the training run, on the split it validated on")
        ds.keep_only(np.setdiff1d(np.arange(len(ds)), fixed_subset(len(ds), exclude_selection)))
    subset = bool(exclude_selection) or 0 < limit < len(ds)
    if 0 < limit < len(ds):
        ds.keep_only(fixed_subset(len(ds), limit, seed))
    if subset:
        ds.unmatched = []  # a subset's misses cannot be told apart: only whole splits count them
    for inst in getattr(ds, "unmatched", []):
        misses[inst.obj_id] = misses.get(inst.obj_id, 0) + 1
    points = {i: ds.reader.model_points(i, n=n_points) for i in present}
    return EvaluationSet(ds, objects, points, misses, translation, rotation)


def objects_from_checkpoint(ckpt: dict) -> tuple[ObjectInfo, ...]:
    """The objects a checkpoint was trained on (metres), obj_index order."""
    return tuple(ObjectInfo.from_dict(o) for o in ckpt["objects"])


def torch_predictor(model) -> Predictor:
    """A PyTorch model as a predictor (numpy in, numpy out, fp32, inference mode)."""
    import torch

    model.eval()

    def run(images: np.ndarray, obj_index: np.ndarray, geometry: np.ndarray | None = None) -> np.ndarray:
        geo = None if geometry is None else torch.from_numpy(np.asarray(geometry, np.float32))
        with torch.inference_mode():
            return model(torch.from_numpy(images), torch.from_numpy(obj_index), geo).float().numpy()

    return run


def batch_crop_geometry(batch: dict):
    """(B, 3) float32 torch tensor: `runtime.geometry.crop_geometry` of a batch's `K` and `box`."""
    import torch

    return torch.from_numpy(crop_geometry(_np(batch["K"]), _np(batch["box"])))


def with_progress(batches: Iterable[dict], total: int, label: str) -> Iterator[dict]:
    """`batches` unchanged, counted in crops (`len(obj_id)`) on a progress bar on stderr:
    scoring a split with test-time crops takes minutes per backend. Without tqdm (it comes
    with the train extra), no bar."""
    try:
        from tqdm import tqdm
    except ImportError:
        yield from batches
        return
    with tqdm(total=total, unit="crop", desc=label, dynamic_ncols=True, mininterval=2.0) as bar:
        for b in batches:
            yield b
            bar.update(len(b["obj_id"]))


def iterate(dataset, batch_size: int = 64, limit: int = 0) -> Iterator[dict]:
    """Batches of numpy arrays over a dataset of dict items, in order."""
    n = len(dataset) if not limit else min(limit, len(dataset))
    for start in range(0, n, batch_size):
        items = [dataset[i] for i in range(start, min(start + batch_size, n))]
        yield {k: np.stack([np.asarray(it[k]) for it in items]) for k in items[0]}


def predict(predictor: Predictor, batches: Iterable[dict], translation: str,
            rotation: str = "egocentric", objects: Iterable[ObjectInfo] = ()) -> list[PoseRecord]:
    """Run `predictor` over batches of dataset items and decode the poses.

    Args:
        predictor: see module doc.
        batches: dicts with `image` (B,3,S,S), `obj_index` (B,), `obj_id` (B,), `K` (B,3,3),
            `box` (B,3) [px], `R` (B,3,3), `t` (B,3) [m], `scene_id`, `im_id` (B,); numpy or
            torch (converted with np.asarray); with test-time crops also `tta_image`
            (B,N-1,3,S,S) and `tta_box` (B,N-1,3), whose poses are averaged with the nominal's.
        translation: the model's translation mode.
        rotation: the model's rotation mode.
        objects: the model's objects, whose depth corrections (`ObjectInfo.depth_correction`),
            box refinements and paint checks are applied as the runtime applies them; none
            given: uncorrected.
    """
    objects = tuple(objects)
    records: list[PoseRecord] = []
    for b in batches:
        image, index, K, box, ids = (_np(b[k]) for k in ("image", "obj_index", "K", "box", "obj_id"))
        n = 1
        if "tta_image" in b:  # test-time crops: the nominal crop and the others, decoded together
            n = 1 + _np(b["tta_box"]).shape[1]
            image = np.concatenate([image[:, None], _np(b["tta_image"])], axis=1).reshape(-1, *image.shape[1:])
            box = np.concatenate([box[:, None], _np(b["tta_box"])], axis=1).reshape(-1, 3)
            index, K, ids = (np.repeat(a, n, axis=0) for a in (index, K, ids))
        out = predictor(image.astype(np.float32), index.astype(np.int64), crop_geometry(K, box))
        R, t = decode_pose(out, K, box, translation, rotation, depth_coefficients(objects, ids))
        if n > 1:
            R, t = combine_poses(*unturn(R, t, K, box, n), n)
        boxed = "det_box" in b
        if boxed:
            t, _ = refine_batch(R, t, _np(b["obj_id"]), _np(b["K"]), _np(b["det_box"]), objects,
                                _np(b["frame_size"]))
        R, _ = resolve_batch(R, t, _np(b["obj_id"]), _np(b["image"]), _np(b["K"]), _np(b["box"]), objects)
        for i in range(len(R)):
            records.append(PoseRecord(
                obj_id=int(_np(b["obj_id"])[i]), scene_id=int(_np(b["scene_id"])[i]),
                im_id=int(_np(b["im_id"])[i]), R_est=R[i], t_est=t[i],
                R_gt=_np(b["R"])[i].astype(np.float64), t_gt=_np(b["t"])[i].astype(np.float64),
                K=_np(b["K"])[i].astype(np.float64),
                det_box=_np(b["det_box"])[i].astype(np.float64) if boxed else None,
                frame_size=_np(b["frame_size"])[i] if boxed else None,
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
            "obj_id": obj_id, "symmetric": o.symmetric, "diameter_m": o.diameter, "n": len(e),
            "missed": len(missed),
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
    save_figure(fig, path)
    plt.close(fig)


def save_figure(fig, path: str | Path) -> None:
    """A matplotlib figure as an image at `path` (format from the suffix), written atomically."""
    import io

    from runtime.model_file import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png")
    atomic_write_bytes(Path(path), lambda f: f.write(buf.getvalue()))


def save_summary(summary: dict, path: str | Path) -> None:
    """`summary` as JSON at `path`, written atomically."""
    from runtime.output_paths import write_text_atomic

    write_text_atomic(path, json.dumps(summary, indent=1))


def _np(x) -> np.ndarray:
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)
