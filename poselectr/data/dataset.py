"""PyTorch dataset of object crops with pose targets, over any BOP dataset (this module imports torch).

One network serves all objects of a dataset, with an object-aware head: the object's index comes
with its box (from the ground truth, or from the detector's class at test time), as in GDR-Net.
The team chose that over one network per object: one training run and one exported model for a
whole dataset, and the backbone shares what all objects have in common. So each item carries
`obj_index`, the position of its obj_id in the dataset's sorted object list (`obj_ids`).

Item (a dict):

* ``image``: (3, S, S) float32, RGB, normalized with the ImageNet mean/std.
* ``obj_index``: int64 index into `obj_ids`; ``obj_id``: int64 BOP id.
* ``R``: (3, 3) float32 rotation; ``t``: (3,) float32 translation [m] (model-to-camera).
* ``target``: (12,) float32 = `runtime.geometry.encode_rotation(R, t, rotation)` row-major, then
  `encode_translation(t, K, box, mode)`: the exact numbers the network regresses and the runtime
  decodes.
* ``K``: (3, 3) float32 camera matrix [px]; ``box``: (3,) float32 crop box (cx, cy, size) [px].
* ``scene_id``, ``im_id``, ``gt_index``: int64 BOP ids; ``score``: float32 detection score (1
  for ground-truth boxes).

Crops: a square `runtime.geometry.square_box` around bbox_visib (or bbox_obj), scale 1.2; in
training the scale is drawn from `scale_jitter` and the centre is shifted by up to `shift_jitter`
of the box size per axis, and `ColorAugment` runs on the crop. The frame is decoded once per item
and only the crop is warped and augmented, which keeps one worker well above 100 crops/s.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import torch

from poselectr.data.augment import ColorAugment
from poselectr.data.bop import BopReader, Detection, Instance, box_iou, load_detections
from runtime.errors import PoselectrError
from runtime.geometry import TRANSLATION_MODES, encode_rotation, encode_translation, square_box
from runtime.preprocess import crop as runtime_crop
from runtime.test_time_crops import check_count, crop_angles, shifted_squares

_log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MAX_SUBSTITUTES = 16  # damaged images in a row tolerated in training before giving up


class _Undecodable(Exception):
    def __init__(self, path: str) -> None:
        super().__init__(path)
        self.path = path


class PoseCropDataset(torch.utils.data.Dataset):
    """Object crops and pose targets from one split of a BOP dataset.

    Args:
        root: dataset root, or a `BopReader` on it.
        split: split folder ("train", "test", "train_pbr", ...).
        input_size: crop side S [px] fed to the network.
        train: jitter the boxes and augment colours (else the fixed nominal crop).
        translation: "site" (crop-relative, default) or "absolute"; see runtime.geometry.
        rotation: "egocentric" or "allocentric": how `target`'s rotation is encoded.
        box: "visib" or "obj": which GT box the crop is built around.
        scale: crop side / box side without jitter.
        scale_jitter: (lo, hi) range of that ratio in training.
        shift_jitter: largest centre shift in training, as a fraction of the box size per axis.
        augment: colour augmentation for training; None for the default `ColorAugment()`,
            False for none.
        min_visib: instances less visible than this are skipped (counts are logged).
        targets: BOP targets file selecting instances (True: ROOT/test_targets_bop19.json).
        detections: BOP detection file; each instance is then cropped around the detection of
            its object that overlaps it most (instances without a detection are skipped and
            counted in `skipped`, which an evaluation must count as misses).
        obj_ids: restrict to these objects; `obj_ids` of the dataset is still the full sorted
            list unless `object_list` is given.
        object_list: the object ids that define `obj_index` (pass the trained model's list so
            indices agree across datasets); defaults to all objects of the dataset.
        scene_ids: restrict to these scenes.
        test_time_crops: N >= 1 crops per item for evaluation (`runtime.test_time_crops`): the
            nominal crop is `image`, the N - 1 others (shifted or turned) `tta_image` (N - 1, 3, S, S) with
            their boxes `tta_box` (N - 1, 3); one image decode serves all N.
        seed: None draws fresh jitter every time; an int makes item i of epoch e reproducible
            (call `set_epoch` each epoch to vary it).
    """

    def __init__(
        self,
        root: str | Path | BopReader,
        split: str,
        *,
        input_size: int = 128,
        train: bool = False,
        translation: str = "site",
        rotation: str = "egocentric",
        box: str = "visib",
        scale: float = 1.2,
        scale_jitter: tuple[float, float] = (1.0, 1.5),
        shift_jitter: float = 0.15,
        augment: ColorAugment | None | bool = None,
        min_visib: float = 0.1,
        targets: str | Path | bool | None = None,
        detections: str | Path | None = None,
        obj_ids: list[int] | None = None,
        object_list: list[int] | None = None,
        scene_ids: list[int] | None = None,
        seed: int | None = None,
        test_time_crops: int = 1,
    ) -> None:
        if translation not in TRANSLATION_MODES:
            raise PoselectrError(f"unknown translation mode {translation!r}; choose one of {TRANSLATION_MODES}")
        if box not in ("visib", "obj"):
            raise PoselectrError(f"box must be 'visib' or 'obj', got {box!r}")
        if input_size < 8:
            raise PoselectrError(f"input_size must be at least 8 px, got {input_size}")
        self.reader = root if isinstance(root, BopReader) else BopReader(root)
        self.split = split
        self.input_size = int(input_size)
        self.train = bool(train)
        self.translation = translation
        self.rotation = rotation
        self.box_key = box
        self.scale = float(scale)
        self.scale_jitter = (float(scale_jitter[0]), float(scale_jitter[1]))
        self.shift_jitter = float(shift_jitter)
        self.test_time_crops = check_count(test_time_crops)
        if train and self.test_time_crops > 1:
            raise PoselectrError("test-time crops are for evaluation; a training dataset jitters its own crops")
        if augment is None:
            augment = ColorAugment() if train else False
        self.augment = augment or None
        self.seed = seed
        self.epoch = 0
        self.bad_images: set[str] = set()  # damaged files met so far (in this process)
        self.obj_ids = sorted(object_list) if object_list is not None else self.reader.obj_ids
        self._index = {o: i for i, o in enumerate(self.obj_ids)}
        missing = [o for o in (obj_ids or []) if o not in self._index]
        if missing:
            raise PoselectrError(f"objects {missing} are not in the object list {self.obj_ids}")
        instances = self.reader.instances(split, min_visib=min_visib, targets=targets, obj_ids=obj_ids,
                                          scene_ids=scene_ids)
        instances = [i for i in instances if i.obj_id in self._index]
        self.skipped = dict(self.reader.last_skipped)
        self.det_boxes: list[Detection | None] = [None] * len(instances)
        self.unmatched: list[Instance] = []  # instances no detection was found for
        if detections is not None:
            instances, self.det_boxes = self._match_detections(instances, load_detections(detections))
        if not instances:
            raise PoselectrError(
                f"no usable instances in {self.reader.root / split} (skipped: {self.skipped or 'none'}); "
                f"check the split, min_visib and object ids"
            )
        self.instances: list[Instance] = instances
        self._mean = np.array(IMAGENET_MEAN, dtype=np.float32)
        self._inv_std = 1.0 / np.array(IMAGENET_STD, dtype=np.float32)

    def _match_detections(
        self, instances: list[Instance], dets: dict[tuple[int, int], list[Detection]]
    ) -> tuple[list[Instance], list[Detection | None]]:
        kept, boxes = [], []
        used: set[tuple[int, int, int]] = set()
        for inst in instances:
            cands = [
                (k, d) for k, d in enumerate(dets.get((inst.scene_id, inst.im_id), []))
                if d.obj_id == inst.obj_id and (inst.scene_id, inst.im_id, k) not in used
            ]
            if not cands:
                self.skipped["no detection"] = self.skipped.get("no detection", 0) + 1
                self.unmatched.append(inst)
                continue
            # Most overlap with this instance wins (several instances of one object each get their
            # own detection); ties go to the higher score, since lists are sorted by score.
            k, best = max(cands, key=lambda kd: box_iou(kd[1].bbox, inst.bbox_visib))
            used.add((inst.scene_id, inst.im_id, k))
            kept.append(inst)
            boxes.append(best)
        if self.skipped.get("no detection"):
            _log.warning(
                "%s: %d of %d instances have no detection of their object and are skipped",
                self.split, self.skipped["no detection"], len(instances),
            )
        return kept, boxes

    def __len__(self) -> int:
        return len(self.instances)

    def keep_only(self, indices: np.ndarray) -> None:
        """Keep items `indices` (in that order) and nothing else."""
        self.instances = [self.instances[i] for i in indices]
        self.det_boxes = [self.det_boxes[i] for i in indices]

    def set_epoch(self, epoch: int) -> None:
        """Vary the (seeded) jitter per epoch."""
        self.epoch = int(epoch)

    def obj_index(self, obj_id: int) -> int:
        return self._index[obj_id]

    def crop_box(self, i: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """The square crop box (cx, cy, size) [px] of item i (jittered when rng is given)."""
        det = self.det_boxes[i]
        inst = self.instances[i]
        x, y, w, h = (float(v) for v in (det.bbox if det is not None else getattr(inst, f"bbox_{self.box_key}")))
        w, h = max(w, 1.0), max(h, 1.0)
        if rng is None:
            return square_box(x, y, w, h, self.scale)
        box = square_box(x, y, w, h, rng.uniform(*self.scale_jitter))
        side = max(w, h)
        box[:2] += rng.uniform(-self.shift_jitter, self.shift_jitter, size=2) * side
        return box

    def _rng(self, i: int) -> np.random.Generator:
        if self.seed is None:
            return np.random.default_rng()
        return np.random.default_rng((int(self.seed), self.epoch, int(i)))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not self.train:
            return self._item(i)
        # In training a damaged image must not end the run hours in: warn, count, and serve the
        # next item instead. Evaluation raises, since a substitute would misstate the results.
        for k in range(MAX_SUBSTITUTES + 1):
            j = (i + k) % len(self.instances)
            try:
                return self._item(j)
            except _Undecodable as e:
                if e.path not in self.bad_images:
                    self.bad_images.add(e.path)
                    _log.warning("cannot decode %s (damaged file, skipped; %d so far); regenerate or "
                                 "re-extract it", e.path, len(self.bad_images))
        raise PoselectrError(
            f"{MAX_SUBSTITUTES + 1} images in a row cannot be decoded (last: {sorted(self.bad_images)[-1]}); "
            f"the dataset is damaged: regenerate or re-extract it"
        )

    def _item(self, i: int) -> dict[str, torch.Tensor]:
        inst = self.instances[i]
        rng = self._rng(i) if self.train else None
        box = self.crop_box(i, rng)
        img = cv2.imread(str(inst.rgb_path), cv2.IMREAD_COLOR)
        if img is None:
            if self.train:
                raise _Undecodable(str(inst.rgb_path))
            raise PoselectrError(f"cannot decode {inst.rgb_path}; the file is damaged: re-extract or regenerate it")
        S = self.input_size
        # The runtime's own crop (same map, interpolation and black border), so training crops
        # and deployed crops cannot drift apart.
        crop = cv2.cvtColor(runtime_crop(img, box, S), cv2.COLOR_BGR2RGB)
        if self.augment is not None and rng is not None:
            x = self.augment(crop, rng)
        else:
            x = crop.astype(np.float32) * np.float32(1.0 / 255.0)
        x = (x - self._mean) * self._inv_std
        extra = {}
        if self.test_time_crops > 1:
            boxes = shifted_squares(box[None], self.test_time_crops)[1:]
            angles = crop_angles(self.test_time_crops)[1:]
            shifted = [cv2.cvtColor(runtime_crop(img, b, S, float(a)), cv2.COLOR_BGR2RGB).astype(np.float32)
                       * np.float32(1.0 / 255.0) for b, a in zip(boxes, angles, strict=True)]
            extra = {"tta_image": torch.from_numpy(np.ascontiguousarray(
                         ((np.stack(shifted) - self._mean) * self._inv_std).transpose(0, 3, 1, 2))),
                     "tta_box": torch.from_numpy(boxes.astype(np.float32))}
        code = encode_translation(inst.t, inst.K, box, self.translation)
        rot = encode_rotation(inst.R, inst.t, self.rotation)
        target = np.concatenate([rot.reshape(9), code]).astype(np.float32)
        det = self.det_boxes[i]
        source = det.bbox if det is not None else getattr(inst, f"bbox_{self.box_key}")
        return {
            "image": torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1))),
            "obj_index": torch.tensor(self._index[inst.obj_id], dtype=torch.int64),
            "obj_id": torch.tensor(inst.obj_id, dtype=torch.int64),
            "R": torch.from_numpy(inst.R.astype(np.float32)),
            "t": torch.from_numpy(inst.t.astype(np.float32)),
            "target": torch.from_numpy(target),
            "K": torch.from_numpy(inst.K.astype(np.float32)),
            "box": torch.from_numpy(box.astype(np.float32)),
            # the box the crop was cut around (before its jitter) and the frame's (W, H) [px]:
            # what the decoder's box refinement (`runtime.box_fit`) reads
            "det_box": torch.tensor(np.asarray(source, np.float32).reshape(4)),
            "frame_size": torch.tensor([img.shape[1], img.shape[0]], dtype=torch.int64),
            "scene_id": torch.tensor(inst.scene_id, dtype=torch.int64),
            "im_id": torch.tensor(inst.im_id, dtype=torch.int64),
            "gt_index": torch.tensor(inst.gt_index, dtype=torch.int64),
            "score": torch.tensor(det.score if det is not None else 1.0, dtype=torch.float32),
            **extra,
        }


def fixed_subset(n: int, size: int, seed: int = 0) -> np.ndarray:
    """(size,) sorted indices of the fixed random subset of n items: the crops `poselectr train
    --val-limit` validates on and `poselectr eval --limit` scores (seed 0 for both)."""
    return np.sort(np.random.default_rng(seed).choice(n, size=size, replace=False))


def worker_init_fn(worker_id: int) -> None:
    """DataLoader worker setup: one OpenCV thread per worker (the workers are the parallelism)."""
    cv2.setNumThreads(1)


def denormalize(image: torch.Tensor) -> np.ndarray:
    """(3, S, S) normalized tensor -> (S, S, 3) uint8 RGB, for looking at crops."""
    x = image.detach().cpu().numpy().transpose(1, 2, 0)
    x = x * np.array(IMAGENET_STD, dtype=np.float32) + np.array(IMAGENET_MEAN, dtype=np.float32)
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)
