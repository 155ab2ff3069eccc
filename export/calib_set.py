"""The int8 calibration set: network inputs the quantizer runs to measure activation ranges.

On disk a set is a folder::

    images.npy      (N, 3, S, S) float32, already normalized network input (model colour order)
    obj_index.npy   (N,) int64, the model's ``obj_index`` input for each crop
    meta.json       format version, input_size, count, mean/std, colour, source, sha256

The core, `write_calibration_set`, takes any iterable of already-preprocessed crops, so a BOP
dataset reader, a synthetic renderer or a frame source can feed it without this module knowing
them (and without torch). `build_from_source` feeds it frames from an image folder, a video or a
camera through the runtime's own `Preprocessor`, so the quantizer sees exactly the inputs the
deployed runtime will produce.

The sha256 covers the array shapes and bytes (see `calibration_hash`); export copies it into the
model's metadata (``calibration_hash``), so a quantized model names the data it was calibrated
on, and `load_calibration_set` refuses a set whose files no longer match their hash.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.errors import PoselectrError
from runtime.metadata import ModelMetadata
from runtime.model_file import COLOURS

IMAGES_FILE = "images.npy"
OBJ_INDEX_FILE = "obj_index.npy"
META_FILE = "meta.json"
FORMAT_VERSION = 1
_HASH_TAG = b"poselectr-calibration-set-v1"
_TOL = 1e-3  # slack on the normalized value range, for float rounding


class CalibrationSetError(PoselectrError, ValueError):
    """A calibration set that is missing, empty, corrupt, or made for another model input."""


@dataclass(frozen=True, eq=False)
class CalibrationSet:
    """A calibration set in memory (arrays may be read-only memory maps of the files).

    Attributes:
        images: (N, 3, S, S) float32 normalized network inputs.
        obj_index: (N,) int64 object indices (into the model's objects).
        input_size: S [px].
        mean: per-channel mean, std: per-channel std the images were normalized with
            (x / 255 - mean) / std, in the model's colour order.
        colour: "RGB" or "BGR", the channel order of `images`.
        source: where the crops came from, for people.
        sha256: `calibration_hash` of the arrays.
        path: the folder, when read from or written to disk.
    """

    images: np.ndarray
    obj_index: np.ndarray
    input_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    colour: str
    source: str
    sha256: str
    path: Path | None = None

    def __len__(self) -> int:
        return int(self.images.shape[0])


def _hasher(n: int, size: int) -> hashlib._Hash:
    h = hashlib.sha256(_HASH_TAG)
    # The shapes are part of the hash, so equal bytes laid out differently never collide.
    h.update(np.array([n, 3, size, size], dtype="<i8").tobytes())
    return h


def calibration_hash(images: np.ndarray, obj_index: np.ndarray) -> str:
    """sha256 hex digest of a calibration set's arrays.

    Defined over little-endian float32 images in C order, then little-endian int64 indices, after
    a tag and the shape, so it is the same on every platform and for memory maps and copies.

    Args:
        images: (N, 3, S, S) network inputs (cast to float32).
        obj_index: (N,) object indices (cast to int64).
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[1] != 3 or images.shape[2] != images.shape[3]:
        raise CalibrationSetError(f"calibration images must be (N, 3, S, S), got {images.shape}")
    h = _hasher(images.shape[0], images.shape[2])
    # Chunked, so hashing a memory map does not pull a copy of the whole set into memory.
    for i in range(0, images.shape[0], 64):
        h.update(np.ascontiguousarray(images[i : i + 64], dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(obj_index, dtype="<i8").tobytes())
    return h.hexdigest()


def value_range(mean: Sequence[float], std: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel (lo, hi) that (x - mean) / std can take for pixels x in [0, 1]."""
    mean = np.asarray(mean, dtype=np.float64)
    std = np.asarray(std, dtype=np.float64)
    a, b = (0.0 - mean) / std, (1.0 - mean) / std
    return np.minimum(a, b), np.maximum(a, b)


def write_calibration_set(
    items: Iterable[tuple[np.ndarray, int]],
    out_dir: str | Path,
    *,
    input_size: int,
    mean: Sequence[float],
    std: Sequence[float],
    colour: str = "RGB",
    source: str | Callable[[], str],
    num_objects: int | None = None,
    max_items: int | None = None,
    overwrite: bool = False,
) -> CalibrationSet:
    """Write a calibration set from preprocessed crops, streaming (memory stays one crop).

    Args:
        items: (crop, obj_index) pairs; crop (3, S, S) float normalized network input as the
            runtime's preprocessing makes it, obj_index the model's object index for it.
        out_dir: folder to create; it is written beside and moved into place at the end, so a
            crash never leaves a half-written set under this name.
        input_size: S [px], the model's input side.
        mean, std: the normalization the crops went through (recorded, and used to check them).
        colour: channel order of the crops, "RGB" or "BGR".
        source: human-readable description of where the crops came from, or a callable that
            returns it once `items` is consumed (for generators that count what they read).
        num_objects: when given, every obj_index must be below it.
        max_items: stop after this many crops (None: consume all of `items`).
        overwrite: replace an existing set at `out_dir`.

    Returns:
        The set, with its arrays read back as memory maps and its hash.

    Raises:
        CalibrationSetError: no crops, a crop of the wrong shape, dtype or value range, a bad
            obj_index, or `out_dir` exists and `overwrite` is False.
    """
    out_dir = Path(out_dir)
    size = int(input_size)
    if size <= 0:
        raise CalibrationSetError(f"input size must be positive, got {input_size}")
    if colour not in COLOURS:
        raise CalibrationSetError(f"colour must be RGB or BGR, got {colour!r}")
    if len(mean) != 3 or len(std) != 3 or not all(s > 0 for s in std):
        raise CalibrationSetError(f"mean and std must be 3 values with std > 0, got {mean}, {std}")
    if out_dir.exists() and not overwrite:
        raise CalibrationSetError(f"{out_dir} already exists; pass overwrite=True to replace it")
    if not out_dir.parent.is_dir():
        raise CalibrationSetError(f"cannot write {out_dir}: folder {out_dir.parent} does not exist")
    lo, hi = value_range(mean, std)
    lo, hi = lo.reshape(3, 1, 1) - _TOL, hi.reshape(3, 1, 1) + _TOL

    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        indices: list[int] = []
        raw_path = tmp / "images.raw"
        with open(raw_path, "wb") as raw:
            if max_items is None or max_items > 0:
                for k, item in enumerate(items):
                    crop, idx = _check_item(item, k, size, lo, hi, num_objects)
                    raw.write(crop.tobytes())
                    indices.append(idx)
                    if max_items is not None and len(indices) >= max_items:
                        break  # before pulling another item: a camera source would wait for it
        n = len(indices)
        if n == 0:
            raise CalibrationSetError(
                f"no crops for the calibration set {out_dir} (the source gave none); check the "
                "frame source and, if boxes were given, that they name frames that exist"
            )
        obj_index = np.asarray(indices, dtype="<i8")
        # images.npy = .npy header + the raw bytes, copied once; the hash is computed on the way.
        h = _hasher(n, size)
        with open(tmp / IMAGES_FILE, "wb") as f, open(raw_path, "rb") as raw:
            np.lib.format.write_array_header_1_0(
                f, {"descr": "<f4", "fortran_order": False, "shape": (n, 3, size, size)}
            )
            while chunk := raw.read(1 << 22):
                h.update(chunk)
                f.write(chunk)
        raw_path.unlink()
        h.update(obj_index.tobytes())
        digest = h.hexdigest()
        np.save(tmp / OBJ_INDEX_FILE, obj_index)
        meta = {
            "format_version": FORMAT_VERSION,
            "count": n,
            "input_size": size,
            "mean": [float(v) for v in mean],
            "std": [float(v) for v in std],
            "colour": colour,
            "source": source() if callable(source) else str(source),
            "sha256": digest,
            "objects_used": sorted({int(i) for i in indices}),
        }
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return load_calibration_set(out_dir, size)


def _check_item(item, k: int, size: int, lo: np.ndarray, hi: np.ndarray,
                num_objects: int | None) -> tuple[np.ndarray, int]:
    try:
        crop, idx = item
    except (TypeError, ValueError):
        raise CalibrationSetError(
            f"calibration item {k} is not a (crop, obj_index) pair"
        ) from None
    crop = np.asarray(crop)
    if crop.shape != (3, size, size):
        raise CalibrationSetError(
            f"calibration crop {k} has shape {crop.shape}, expected (3, {size}, {size}): crops "
            "must be one preprocessed network input each, channels first"
        )
    if crop.dtype.kind != "f":
        raise CalibrationSetError(
            f"calibration crop {k} is {crop.dtype}; expected normalized float input (run the "
            "runtime's preprocessing first, not raw pixels)"
        )
    crop = np.ascontiguousarray(crop, dtype="<f4")
    if not np.all(np.isfinite(crop)):
        raise CalibrationSetError(f"calibration crop {k} contains NaN or inf")
    # A value outside what (x/255 - mean)/std can produce means the crop was normalized another
    # way (or not at all) than the recorded mean/std say: quantization ranges would be wrong.
    if np.any(crop < lo) or np.any(crop > hi):
        raise CalibrationSetError(
            f"calibration crop {k} spans [{float(crop.min()):.3g}, {float(crop.max()):.3g}], "
            f"outside the range the given mean/std allow ([{float(lo.min()):.3g}, "
            f"{float(hi.max()):.3g}]); it was normalized differently or not at all"
        )
    if isinstance(idx, (bool, np.bool_)) or not isinstance(idx, (int, np.integer)):
        raise CalibrationSetError(f"calibration item {k}: obj_index must be an integer, got {idx!r}")
    idx = int(idx)
    if idx < 0 or (num_objects is not None and idx >= num_objects):
        bound = f"0..{num_objects - 1}" if num_objects is not None else ">= 0"
        raise CalibrationSetError(f"calibration item {k}: obj_index {idx} is not in {bound}")
    return crop, idx


def load_calibration_set(
    path: str | Path,
    expected_input_size: int,
    *,
    expected_mean: Sequence[float] | None = None,
    expected_std: Sequence[float] | None = None,
    expected_colour: str | None = None,
    verify: bool = True,
    mmap: bool = True,
) -> CalibrationSet:
    """Read a calibration set and check that it fits the model being quantized.

    Args:
        path: the set's folder.
        expected_input_size: the model's input side S [px].
        expected_mean, expected_std, expected_colour: when given, the set must have been
            normalized this way (the model's metadata), else its ranges are the wrong ones.
        verify: recompute the sha256 and compare with meta.json (reads every byte once).
        mmap: memory-map the images instead of reading them into memory.

    Returns:
        The set.

    Raises:
        CalibrationSetError: missing files, malformed meta, an empty set, another input size or
            normalization, arrays that disagree with meta.json, or a hash mismatch.
    """
    path = Path(path)
    if not path.is_dir():
        raise CalibrationSetError(
            f"calibration set {path} does not exist (build one with "
            "export.calib_set.build_from_source or write_calibration_set)"
        )
    for name in (META_FILE, IMAGES_FILE, OBJ_INDEX_FILE):
        if not (path / name).is_file():
            raise CalibrationSetError(f"calibration set {path} lacks {name}; rebuild it")
    try:
        meta = json.loads((path / META_FILE).read_text(encoding="utf-8"))
        version = meta.get("format_version")
        size = int(meta["input_size"])
        count = int(meta["count"])
        mean = tuple(float(v) for v in meta["mean"])
        std = tuple(float(v) for v in meta["std"])
        colour = str(meta["colour"])
        source = str(meta.get("source", ""))
        digest = str(meta["sha256"])
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as e:
        raise CalibrationSetError(f"{path / META_FILE} is not valid JSON: {e}") from None
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationSetError(f"{path / META_FILE} is incomplete or malformed: {e}") from None
    if version != FORMAT_VERSION:
        raise CalibrationSetError(
            f"calibration set {path} has format version {version!r}, this version reads "
            f"{FORMAT_VERSION}; rebuild it"
        )
    if count == 0:
        raise CalibrationSetError(f"calibration set {path} is empty (0 crops); rebuild it from frames")
    if size != int(expected_input_size):
        raise CalibrationSetError(
            f"calibration set {path} holds {size}x{size} crops but the model takes "
            f"{expected_input_size}x{expected_input_size}; build a set for this model"
        )
    for what, want, got in (("mean", expected_mean, mean), ("std", expected_std, std)):
        if want is not None and not np.allclose(want, got, rtol=0, atol=1e-6):
            raise CalibrationSetError(
                f"calibration set {path} was normalized with {what} {list(got)}, the model uses "
                f"{list(want)}; build a set for this model"
            )
    if expected_colour is not None and expected_colour != colour:
        raise CalibrationSetError(
            f"calibration set {path} is {colour}, the model takes {expected_colour}; build a set "
            "for this model"
        )
    try:
        images = np.load(path / IMAGES_FILE, mmap_mode="r" if mmap else None, allow_pickle=False)
        obj_index = np.load(path / OBJ_INDEX_FILE, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise CalibrationSetError(f"calibration set {path}: cannot read its arrays: {e}") from None
    if images.dtype != np.float32 or images.shape != (count, 3, size, size):
        raise CalibrationSetError(
            f"calibration set {path}: {IMAGES_FILE} is {images.dtype} {images.shape}, meta.json "
            f"says float32 {(count, 3, size, size)}; rebuild it"
        )
    if obj_index.dtype != np.int64 or obj_index.shape != (count,):
        raise CalibrationSetError(
            f"calibration set {path}: {OBJ_INDEX_FILE} is {obj_index.dtype} {obj_index.shape}, "
            f"expected int64 ({count},); rebuild it"
        )
    if verify:
        actual = calibration_hash(images, obj_index)
        if actual != digest:
            raise CalibrationSetError(
                f"calibration set {path} does not match its sha256 (files changed or corrupt: "
                f"{actual[:12]}... vs {digest[:12]}... in meta.json); rebuild it"
            )
    return CalibrationSet(
        images=images, obj_index=obj_index, input_size=size, mean=mean, std=std, colour=colour,
        source=source, sha256=digest, path=path,
    )


def build_from_source(
    source,
    out_dir: str | Path,
    metadata: ModelMetadata,
    *,
    boxes=None,
    intrinsics=None,
    every: int = 1,
    max_items: int = 512,
    overwrite: bool = False,
) -> CalibrationSet:
    """Build a calibration set from frames, preprocessed exactly as the runtime does.

    Args:
        source: a `runtime.sources.FrameSource`, or a spec `runtime.sources.open_source` takes
            (image folder, image or video file, camera index, stream URL).
        out_dir: the set's folder (see `write_calibration_set`).
        metadata: the model's metadata: input size, crop scale, colour order, mean/std, objects.
        boxes: a `runtime.boxes.BoxSchedule` of detections per frame: one crop per detection,
            its obj_index from the detection's object id. None: one crop of the whole frame per
            frame, with the obj_index cycling over the model's objects so every object's index
            reaches the quantizer.
        intrinsics: `runtime.intrinsics.CameraIntrinsics`; when given, each crop is
            undistorted, as the runtime does with the same camera.
        every: use every n-th frame (neighbouring video frames add little range information).
        max_items: stop after this many crops.
        overwrite: replace an existing set.

    Returns:
        The written set.

    Raises:
        CalibrationSetError: the source gave no crops, or bad arguments.
        PoselectrError: the source, boxes or frames are unusable (from the runtime).
    """
    from runtime.preprocess import Preprocessor
    from runtime.sources import FrameSource, open_source

    if every < 1:
        raise CalibrationSetError(f"every must be at least 1, got {every}")
    if max_items < 1:
        raise CalibrationSetError(f"max_items must be at least 1, got {max_items}")
    n_obj = len(metadata.objects)
    if n_obj == 0:
        raise CalibrationSetError("the model metadata lists no objects")
    owned = not isinstance(source, FrameSource)
    src = open_source(str(source)) if owned else source
    pre = Preprocessor(metadata, intrinsics=intrinsics, undistort=intrinsics is not None)
    stats = {"frames": 0, "crops": 0}

    def crops() -> Iterator[tuple[np.ndarray, int]]:
        for k, frame in enumerate(src):
            if k % every:
                continue
            stats["frames"] += 1
            if boxes is None:
                batch, _, _ = pre(frame.image, None)
                pairs = [(batch[0], stats["crops"] % n_obj)]
            else:
                dets = boxes.for_frame(frame.index)
                if not dets:
                    continue
                image = pre.prepare_frame(frame.image)
                pairs = []
                for det in dets:
                    # a detection without a box stands for the whole frame, as in the runtime
                    box = None if det[1] is None else [det[1]]
                    batch, _ = pre.crop_boxes(image, box)
                    pairs.append((batch[0], metadata.object_index(int(det[0]))))
            for crop, i in pairs:
                stats["crops"] += 1
                yield crop, i
                if stats["crops"] >= max_items:
                    return

    name = getattr(src, "name", str(source))
    crop_kind = "whole-frame crops" if boxes is None else "detection crops"
    undist = ", undistorted" if intrinsics is not None else ""

    def describe() -> str:
        return (
            f"{stats['crops']} {crop_kind} from {stats['frames']} frames of {name} "
            f"(every {every}{undist}, crop_scale {metadata.crop_scale})"
        )

    try:
        return write_calibration_set(
            crops(), out_dir, input_size=metadata.input_size, mean=metadata.mean,
            std=metadata.std, colour=metadata.colour, source=describe,
            num_objects=n_obj, max_items=max_items, overwrite=overwrite,
        )
    finally:
        if owned:
            src.close()
