"""Reader for datasets in the BOP format (LINEMOD, LM-O, YCB-V, ... and `poselectr synth` output).

Everything leaves this module in metres: BOP stores models and translations in millimetres, and
they are converted here, where they are read. Poses are model-to-camera, OpenCV camera axes.

Bad data is handled in one of two ways. Data that makes a whole file unusable or contradicts
another file (missing or malformed JSON, scene_gt and scene_gt_info disagreeing, an object id the
models do not know) raises a `PoselectrError` naming the file and the fix, before any training
starts. Single instances that cannot serve as training or test samples (too occluded, empty mask,
behind the camera, missing image) are skipped, and the counts per reason are logged once as a
warning, so an epoch never stops half-way on one bad file.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import PoselectrError
from runtime.metadata import ObjectInfo

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif")


def parse_symmetries(entry: dict, path: Path, obj_id: int) -> tuple[
        tuple[tuple[np.ndarray, np.ndarray], ...], tuple[np.ndarray, ...]]:
    """The symmetries of one models_info.json entry, converted from mm to metres.

    Returns:
        (continuous, discrete): continuous ones as (axis (3,), offset (3,) [m]) pairs, discrete
        ones as (4, 4) transforms with the translation in metres.

    Raises:
        PoselectrError: a malformed entry, named with its file and object.
    """
    try:
        cont = tuple((np.asarray(s["axis"], dtype=np.float64).reshape(3),
                      np.asarray(s.get("offset", (0, 0, 0)), dtype=np.float64).reshape(3) / 1000.0)
                     for s in entry.get("symmetries_continuous", []))
        disc = []
        for m in entry.get("symmetries_discrete", []):
            m = np.asarray(m, dtype=np.float64).reshape(4, 4).copy()
            m[:3, 3] /= 1000.0
            disc.append(m)
    except (KeyError, TypeError, ValueError) as e:
        raise PoselectrError(f"{path}: object {obj_id} has a malformed symmetry ({e}); BOP gives "
                             f"continuous ones as axis + offset [mm], discrete ones as 16 numbers") from e
    return cont, tuple(disc)


@dataclass(frozen=True)
class BopObject:
    """One object of the dataset (from models_info.json, converted to metres).

    Attributes:
        obj_id: BOP object id.
        name: a name when the dataset carries one (synth_info.json), else "obj_XXXXXX".
        diameter: largest distance between two model points [m].
        min: (3,) lower corner of the model's axis-aligned box [m].
        size: (3,) extent of that box [m].
        symmetries_continuous: tuple of (axis (3,), offset (3,) [m]).
        symmetries_discrete: tuple of (4, 4) transforms, translation [m].
    """

    obj_id: int
    name: str
    diameter: float
    min: np.ndarray
    size: np.ndarray
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    symmetries_discrete: tuple[np.ndarray, ...] = ()

    @property
    def symmetric(self) -> bool:
        """True when BOP declares any symmetry: such objects are scored with ADD-S."""
        return bool(self.symmetries_continuous or self.symmetries_discrete)

    def info(self, outline: np.ndarray | None = None) -> ObjectInfo:
        """The object as the model file and the runtime carry it (`runtime.metadata.ObjectInfo`),
        with `outline` (M, 3) [m] (`poselectr.data.outline.outline_points`) when given."""
        points = () if outline is None else tuple(tuple(float(c) for c in p) for p in outline)
        return ObjectInfo(obj_id=self.obj_id, name=self.name, diameter=float(self.diameter),
                          symmetric=self.symmetric, bbox_min=tuple(float(v) for v in self.min),
                          bbox_size=tuple(float(v) for v in self.size), outline=points)


@dataclass(frozen=True)
class Instance:
    """One annotated object instance in one image.

    Attributes:
        split: split folder name ("train", "test", "train_pbr", ...).
        scene_id, im_id: BOP scene and image ids.
        gt_index: position of the instance in the image's scene_gt list (names its mask file).
        obj_id: BOP object id.
        R: (3, 3) model-to-camera rotation.
        t: (3,) model-to-camera translation [m].
        K: (3, 3) camera matrix [px].
        bbox_obj: (4,) box (x, y, w, h) [px] of the whole silhouette (may reach past the frame).
        bbox_visib: (4,) box (x, y, w, h) [px] of the visible part.
        visib_fract: visible fraction of the silhouette.
        rgb_path: the image file.
        mask_path: the visible-mask file, None where the dataset has none.
    """

    split: str
    scene_id: int
    im_id: int
    gt_index: int
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    visib_fract: float
    rgb_path: Path
    mask_path: Path | None


@dataclass(frozen=True)
class Detection:
    """One 2D detection from a BOP detection file.

    Attributes:
        obj_id: the detected object's id (BOP's category_id).
        bbox: (4,) box (x, y, w, h) [px].
        score: detector confidence.
    """

    obj_id: int
    bbox: np.ndarray
    score: float


def load_json(path: Path, what: str = "") -> Any:
    """Read a JSON file; a missing or malformed file is a PoselectrError naming it."""
    path = Path(path)
    if not path.is_file():
        hint = f" ({what})" if what else ""
        raise PoselectrError(f"missing {path}{hint}; check the dataset root and split name")
    try:
        with open(path) as fh:
            return json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PoselectrError(f"{path} is not valid JSON ({e}); re-extract or regenerate that file") from e


def _int_keys(d: dict[str, Any], path: Path) -> dict[int, Any]:
    try:
        return {int(k): v for k, v in d.items()}
    except (ValueError, AttributeError) as e:
        raise PoselectrError(f"{path}: keys must be integer ids as in BOP ({e})") from e


class BopReader:
    """A BOP dataset root: models, their info, and the instances of each split.

    Args:
        root: dataset root (holding models/ and split folders such as train/, test/).
        models_dir: models folder name ("models", or BOP's "models_eval" / "models_fine").
    """

    def __init__(self, root: str | Path, models_dir: str = "models") -> None:
        self.root = Path(root)
        self.last_skipped: dict[str, int] = {}  # reason -> count of the last instances() call
        if not self.root.is_dir():
            raise PoselectrError(f"dataset root {self.root} does not exist; pass the folder holding models/ "
                                 "and the splits")
        self.models_path = self.root / models_dir
        info_path = self.models_path / "models_info.json"
        raw = _int_keys(load_json(info_path, "the object list with diameters and symmetries"), info_path)
        names = self._names()
        self.objects: dict[int, BopObject] = {}
        for obj_id, d in sorted(raw.items()):
            try:
                cont, disc = parse_symmetries(d, info_path, obj_id)
                self.objects[obj_id] = BopObject(
                    obj_id=obj_id,
                    name=names.get(obj_id, f"obj_{obj_id:06d}"),
                    diameter=float(d["diameter"]) / 1000.0,
                    min=np.array([d["min_x"], d["min_y"], d["min_z"]], dtype=np.float64) / 1000.0,
                    size=np.array([d["size_x"], d["size_y"], d["size_z"]], dtype=np.float64) / 1000.0,
                    symmetries_continuous=cont,
                    symmetries_discrete=disc,
                )
            except (KeyError, ValueError, TypeError) as e:
                raise PoselectrError(
                    f"{info_path}: object {obj_id} lacks or has a bad {e}; models_info.json needs "
                    f"diameter, min_x/y/z and size_x/y/z in mm (bop_toolkit scripts/calc_model_info.py)"
                ) from e
        if not self.objects:
            raise PoselectrError(f"{info_path} lists no objects")

    def _names(self) -> dict[int, str]:
        p = self.root / "synth_info.json"
        if not p.is_file():
            return {}
        try:
            return {int(o["obj_id"]): str(o["name"]) for o in load_json(p).get("objects", [])}
        except (KeyError, ValueError, TypeError, AttributeError):
            return {}  # names are a convenience; a foreign file of that name must not break reading

    @property
    def obj_ids(self) -> list[int]:
        """Sorted object ids."""
        return sorted(self.objects)

    def symmetric_ids(self) -> list[int]:
        return [i for i in self.obj_ids if self.objects[i].symmetric]

    # ------------------------------------------------------------------------------ models

    def model_path(self, obj_id: int) -> Path:
        self._check_obj(obj_id)
        p = self.models_path / f"obj_{obj_id:06d}.ply"
        if not p.is_file():
            raise PoselectrError(f"missing model {p}; every id in models_info.json needs its obj_XXXXXX.ply")
        return p

    def model_vertices(self, obj_id: int) -> np.ndarray:
        """All vertices of the object's PLY model -> (V, 3) float64 [m]."""
        return _read_ply_vertices(str(self.model_path(obj_id))).copy()

    def info(self, obj_id: int) -> ObjectInfo:
        """Object `obj_id` as a model file carries it, outline included (reads its PLY)."""
        from poselectr.data.outline import outline_points

        self._check_obj(obj_id)
        return self.objects[obj_id].info(outline_points(self.model_vertices(obj_id)))

    def model_points(self, obj_id: int, n: int = 1000, seed: int = 0) -> np.ndarray:
        """Model points for the ADD/ADD-S metrics -> (min(n, V), 3) float64 [m].

        A fixed-seed subset of the PLY's vertices (all of them when there are at most n), as
        BOP's metrics use model vertices.
        """
        v = self.model_vertices(obj_id)
        if len(v) <= n:
            return v
        idx = np.random.default_rng(seed).choice(len(v), size=n, replace=False)
        return v[np.sort(idx)]

    def _check_obj(self, obj_id: int) -> None:
        if obj_id not in self.objects:
            raise PoselectrError(f"object {obj_id} is not in {self.models_path / 'models_info.json'} "
                                 f"(ids: {self.obj_ids})")

    # ------------------------------------------------------------------------------ splits

    def split_path(self, split: str) -> Path:
        p = self.root / split
        if not p.is_dir():
            have = sorted(d.name for d in self.root.iterdir() if d.is_dir() and d.name != self.models_path.name)
            raise PoselectrError(f"no split {split!r} in {self.root} (found: {', '.join(have) or 'none'})")
        return p

    def scene_ids(self, split: str) -> list[int]:
        return sorted(int(d.name) for d in self.split_path(split).iterdir() if d.is_dir() and d.name.isdigit())

    def instances(
        self,
        split: str,
        *,
        min_visib: float = 0.1,
        targets: str | Path | bool | None = None,
        obj_ids: Iterable[int] | None = None,
        scene_ids: Iterable[int] | None = None,
    ) -> list[Instance]:
        """Every usable annotated instance of a split, in (scene, image, gt index) order.

        Args:
            split: split folder name.
            min_visib: instances with a smaller visib_fract are skipped (0 keeps all visible).
            targets: a BOP targets file (e.g. test_targets_bop19.json) selecting instances, True
                for ROOT/test_targets_bop19.json, None for all instances.
            obj_ids: keep only these objects.
            scene_ids: keep only these scenes.
        """
        wanted_objs = set(obj_ids) if obj_ids is not None else None
        for o in wanted_objs or ():
            self._check_obj(o)
        target_counts = self._targets(targets)
        scenes = self.scene_ids(split)
        if scene_ids is not None:
            wanted = set(scene_ids)
            scenes = [s for s in scenes if s in wanted]
        skipped: dict[str, int] = {}
        out: list[Instance] = []
        total = 0
        for scene_id in scenes:
            n, items = self._scene_instances(split, scene_id, min_visib, wanted_objs, target_counts, skipped)
            total += n
            out.extend(items)
        if skipped:
            detail = ", ".join(f"{v} {k}" for k, v in sorted(skipped.items()))
            log.warning("%s/%s: skipped %d of %d instances (%s)", self.root, split, sum(skipped.values()), total,
                        detail)
        self.last_skipped = skipped
        return out

    def _targets(self, targets: str | Path | bool | None) -> dict[tuple[int, int], dict[int, int]] | None:
        """(scene_id, im_id) -> {obj_id: instance count} from a BOP targets file."""
        if targets is None or targets is False:
            return None
        path = self.root / "test_targets_bop19.json" if targets is True else Path(targets)
        if not path.is_absolute() and not path.exists():
            path = self.root / path
        raw = load_json(path, "BOP targets: scene_id, im_id, obj_id, inst_count")
        counts: dict[tuple[int, int], dict[int, int]] = {}
        try:
            for t in raw:
                per_obj = counts.setdefault((int(t["scene_id"]), int(t["im_id"])), {})
                per_obj[int(t["obj_id"])] = per_obj.get(int(t["obj_id"]), 0) + int(t["inst_count"])
        except (KeyError, TypeError, ValueError) as e:
            raise PoselectrError(f"{path}: each target needs scene_id, im_id, obj_id, inst_count ({e})") from e
        return counts

    def _scene_instances(
        self,
        split: str,
        scene_id: int,
        min_visib: float,
        wanted_objs: set[int] | None,
        target_counts: dict[tuple[int, int], dict[int, int]] | None,
        skipped: dict[str, int],
    ) -> tuple[int, list[Instance]]:
        sdir = self.split_path(split) / f"{scene_id:06d}"
        gt_path, info_path, cam_path = sdir / "scene_gt.json", sdir / "scene_gt_info.json", sdir / "scene_camera.json"
        gt_all = _int_keys(load_json(gt_path, "ground-truth poses"), gt_path)
        info_all = _int_keys(
            load_json(info_path, "boxes and visibility; bop_toolkit scripts/calc_gt_info.py computes it"), info_path
        )
        cam_all = _int_keys(load_json(cam_path, "camera matrices"), cam_path)
        rgb_files = _listing(sdir / "rgb")
        mask_files = _listing(sdir / "mask_visib")
        if not rgb_files:
            raise PoselectrError(f"{sdir / 'rgb'} is missing or empty; the scene's images must be in rgb/")

        def skip(reason: str) -> None:
            skipped[reason] = skipped.get(reason, 0) + 1

        out: list[Instance] = []
        total = 0
        for im_id in sorted(gt_all):
            gts = gt_all[im_id]
            infos = info_all.get(im_id)
            if infos is None or len(infos) != len(gts):
                have = "no records" if infos is None else f"{len(infos)} records"
                raise PoselectrError(
                    f"{info_path} has {have} for image {im_id} but {gt_path} has {len(gts)}; the files "
                    f"disagree: regenerate scene_gt_info.json from scene_gt.json (bop_toolkit "
                    f"scripts/calc_gt_info.py, or rerun poselectr synth)"
                )
            if im_id not in cam_all:
                raise PoselectrError(f"{cam_path} has no camera for image {im_id} listed in {gt_path}; "
                                     "regenerate the scene")
            try:
                K = np.asarray(cam_all[im_id]["cam_K"], dtype=np.float64).reshape(3, 3)
            except (KeyError, ValueError, TypeError) as e:
                raise PoselectrError(f"{cam_path}: image {im_id} needs cam_K as 9 numbers ({e})") from e
            rgb_name = next((f"{im_id:06d}{s}" for s in IMAGE_SUFFIXES if f"{im_id:06d}{s}" in rgb_files), None)
            # With targets, only the requested number of instances per object are taken, the most
            # visible first (BOP evaluates inst_count instances of that object in that image).
            budget: dict[int, int] | None = None
            order = range(len(gts))
            if target_counts is not None:
                budget = dict(target_counts.get((scene_id, im_id), {}))
                order = sorted(order, key=lambda k: -float(infos[k].get("visib_fract", 0.0)))
            for gt_index in order:
                gt, info = gts[gt_index], infos[gt_index]
                total += 1
                try:
                    obj_id = int(gt["obj_id"])
                    R = np.asarray(gt["cam_R_m2c"], dtype=np.float64).reshape(3, 3)
                    t = np.asarray(gt["cam_t_m2c"], dtype=np.float64).reshape(3) / 1000.0
                    visib = float(info["visib_fract"])
                    bbox_obj = np.asarray(info["bbox_obj"], dtype=np.float64).reshape(4)
                    bbox_visib = np.asarray(info["bbox_visib"], dtype=np.float64).reshape(4)
                    px_visib = int(info.get("px_count_visib", 1))
                except (KeyError, ValueError, TypeError) as e:
                    raise PoselectrError(
                        f"{gt_path} / {info_path}: image {im_id} instance {gt_index} is malformed ({e}); "
                        f"BOP records need obj_id, cam_R_m2c, cam_t_m2c and bbox_obj, bbox_visib, visib_fract"
                    ) from e
                if obj_id not in self.objects:
                    raise PoselectrError(
                        f"{gt_path}: image {im_id} has object {obj_id}, which {self.models_path / 'models_info.json'} "
                        f"does not list; use the models of the same dataset"
                    )
                if wanted_objs is not None and obj_id not in wanted_objs:
                    skip("other objects")
                    continue
                if budget is not None:
                    if budget.get(obj_id, 0) <= 0:
                        skip("not in targets")
                        continue
                    budget[obj_id] -= 1
                if t[2] <= 0:
                    skip("behind the camera")
                elif px_visib <= 0 or bbox_visib[2] <= 0 or bbox_visib[3] <= 0:
                    skip("not visible (empty mask or out of view)")
                elif visib < min_visib:
                    skip(f"visib_fract < {min_visib:g}")
                elif rgb_name is None:
                    skip("image file missing")
                else:
                    mask_name = f"{im_id:06d}_{gt_index:06d}.png"
                    out.append(
                        Instance(
                            split=split,
                            scene_id=scene_id,
                            im_id=im_id,
                            gt_index=gt_index,
                            obj_id=obj_id,
                            R=R,
                            t=t,
                            K=K,
                            bbox_obj=bbox_obj,
                            bbox_visib=bbox_visib,
                            visib_fract=visib,
                            rgb_path=sdir / "rgb" / rgb_name,
                            mask_path=sdir / "mask_visib" / mask_name if mask_name in mask_files else None,
                        )
                    )
        out.sort(key=lambda x: (x.im_id, x.gt_index))
        return total, out


def _listing(folder: Path) -> set[str]:
    # One directory listing per scene instead of one stat per image keeps indexing 20k images fast.
    try:
        return set(os.listdir(folder))
    except FileNotFoundError:
        return set()


@lru_cache(maxsize=64)
def _read_ply_vertices(path: str) -> np.ndarray:
    """(V, 3) vertices [m] of a BOP PLY model (mm on disk); cached, models are re-read often."""
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise PoselectrError(f"cannot read model {path}: {e}; re-extract the dataset's models") from e
    v = np.asarray(mesh.vertices, dtype=np.float64) / 1000.0
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise PoselectrError(f"model {path} has no vertices; re-extract the dataset's models")
    v.setflags(write=False)
    return v


def load_detections(path: str | Path) -> dict[tuple[int, int], list[Detection]]:
    """A BOP detection file (list of {scene_id, image_id, category_id, bbox, score}).

    Returns:
        (scene_id, im_id) -> detections in that image, highest score first.
    """
    path = Path(path)
    raw = load_json(path, "BOP 2D detections")
    if not isinstance(raw, list):
        raise PoselectrError(f"{path}: a BOP detection file is a JSON list of detections")
    out: dict[tuple[int, int], list[Detection]] = {}
    for i, d in enumerate(raw):
        try:
            key = (int(d["scene_id"]), int(d["image_id"]))
            det = Detection(int(d["category_id"]), np.asarray(d["bbox"], dtype=np.float64).reshape(4),
                            float(d["score"]))
        except (KeyError, ValueError, TypeError) as e:
            raise PoselectrError(
                f"{path}: detection {i} needs scene_id, image_id, category_id, bbox [x, y, w, h], score ({e})"
            ) from e
        out.setdefault(key, []).append(det)
    for dets in out.values():
        dets.sort(key=lambda d: -d.score)
    return out


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (x, y, w, h) boxes [px]."""
    ax0, ay0, aw, ah = (float(v) for v in a)
    bx0, by0, bw, bh = (float(v) for v in b)
    iw = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    ih = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0
