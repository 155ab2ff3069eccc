"""int8 calibration set: round trip, a stable hash, and clear errors for sets that do not fit."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from export.calib_set import (
    CalibrationSetError,
    build_from_source,
    calibration_hash,
    load_calibration_set,
    write_calibration_set,
)
from runtime.boxes import BoxSchedule
from runtime.metadata import ModelMetadata, ObjectInfo
from runtime.postprocess import Detection

S = 32
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
OBJECTS = (
    ObjectInfo(3, "ape", 0.1, False, (-0.05, -0.05, -0.05), (0.1, 0.1, 0.1)),
    ObjectInfo(7, "can", 0.2, True, (-0.05, -0.05, -0.1), (0.1, 0.1, 0.2)),
)
META = ModelMetadata(input_size=S, objects=OBJECTS, mean=MEAN, std=STD)


def _crops(n: int, seed: int = 0) -> list[tuple[np.ndarray, int]]:
    """n normalized crops as the runtime makes them: (x / 255 - mean) / std, RGB."""
    rng = np.random.default_rng(seed)
    pix = rng.integers(0, 256, (n, 3, S, S)).astype(np.float32) / 255.0
    x = (pix - np.float32(MEAN).reshape(1, 3, 1, 1)) / np.float32(STD).reshape(1, 3, 1, 1)
    return [(x[i], i % 2) for i in range(n)]


def _write(path: Path, items, **kw):
    return write_calibration_set(items, path, input_size=S, mean=MEAN, std=STD,
                                 source="unit test", **kw)


def test_round_trip(tmp_path: Path) -> None:
    items = _crops(7)
    cs = _write(tmp_path / "calib", items, num_objects=2)
    assert len(cs) == 7
    back = load_calibration_set(tmp_path / "calib", S)
    assert np.array_equal(back.images, np.stack([c for c, _ in items]))
    assert back.images.dtype == np.float32 and back.images.shape == (7, 3, S, S)
    assert back.obj_index.dtype == np.int64 and back.obj_index.tolist() == [0, 1, 0, 1, 0, 1, 0]
    assert back.sha256 == cs.sha256 == calibration_hash(back.images, back.obj_index)
    assert (back.input_size, back.mean, back.std, back.colour, back.source) == (
        S, MEAN, STD, "RGB", "unit test")
    meta = json.loads((tmp_path / "calib" / "meta.json").read_text())
    assert meta["count"] == 7 and meta["input_size"] == S and meta["sha256"] == cs.sha256
    # Only the set's folder is left behind: no temporary files.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib"]


def test_hash_is_stable_and_specified(tmp_path: Path) -> None:
    items = _crops(5, seed=3)
    a = _write(tmp_path / "a", items)
    b = _write(tmp_path / "b", iter(items))  # a generator gives the same set
    assert a.sha256 == b.sha256
    images = np.stack([c for c, _ in items]).astype("<f4")
    idx = np.array([i for _, i in items], dtype="<i8")
    # The documented definition, recomputed independently.
    ref = hashlib.sha256(b"poselectr-calibration-set-v1")
    ref.update(np.array([5, 3, S, S], dtype="<i8").tobytes())
    ref.update(images.tobytes())
    ref.update(idx.tobytes())
    assert a.sha256 == ref.hexdigest()
    assert calibration_hash(images.astype(np.float64), idx.astype(np.int32)) == a.sha256
    # Any change to values, order or object indices changes it.
    changed = images.copy()
    changed[2, 1, 4, 4] += 1e-3
    assert calibration_hash(changed, idx) != a.sha256
    assert calibration_hash(images[::-1], idx[::-1]) != a.sha256
    assert calibration_hash(images, 1 - idx) != a.sha256


def test_empty_set_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(CalibrationSetError, match="no crops"):
        _write(tmp_path / "empty", [])
    assert not (tmp_path / "empty").exists()
    assert list(tmp_path.iterdir()) == []  # the temporary folder is removed too
    # A set whose files say it is empty (written by hand or by another tool).
    _write(tmp_path / "one", _crops(1))
    meta_path = tmp_path / "one" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["count"] = 0
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CalibrationSetError, match="empty"):
        load_calibration_set(tmp_path / "one", S)


def test_wrong_input_size_is_an_error(tmp_path: Path) -> None:
    _write(tmp_path / "calib", _crops(3))
    with pytest.raises(CalibrationSetError, match=r"32x32 crops but the model takes 64x64"):
        load_calibration_set(tmp_path / "calib", 64)
    with pytest.raises(CalibrationSetError, match=r"shape \(3, 16, 16\), expected \(3, 32, 32\)"):
        _write(tmp_path / "bad", [(np.zeros((3, 16, 16), np.float32), 0)])
    with pytest.raises(CalibrationSetError, match="normalized with mean"):
        load_calibration_set(tmp_path / "calib", S, expected_mean=(0.5, 0.5, 0.5))
    with pytest.raises(CalibrationSetError, match="is RGB, the model takes BGR"):
        load_calibration_set(tmp_path / "calib", S, expected_colour="BGR")


def test_bad_crops_and_corruption(tmp_path: Path) -> None:
    raw = np.full((3, S, S), 128, np.uint8)
    with pytest.raises(CalibrationSetError, match="uint8"):
        _write(tmp_path / "u8", [(raw, 0)])
    with pytest.raises(CalibrationSetError, match="normalized differently or not at all"):
        _write(tmp_path / "f", [(raw.astype(np.float32), 0)])  # 0..255, never normalized
    with pytest.raises(CalibrationSetError, match="obj_index 2 is not in 0..1"):
        _write(tmp_path / "idx", [(_crops(1)[0][0], 2)], num_objects=2)
    with pytest.raises(CalibrationSetError, match="does not exist"):
        load_calibration_set(tmp_path / "missing", S)

    _write(tmp_path / "calib", _crops(4))
    with pytest.raises(CalibrationSetError, match="already exists"):
        _write(tmp_path / "calib", _crops(2))
    assert len(_write(tmp_path / "calib", _crops(2), overwrite=True)) == 2
    f = tmp_path / "calib" / "images.npy"
    data = bytearray(f.read_bytes())
    data[-5] ^= 0xFF  # flip bits of one stored value
    f.write_bytes(bytes(data))
    with pytest.raises(CalibrationSetError, match="does not match its sha256"):
        load_calibration_set(tmp_path / "calib", S)
    (tmp_path / "calib" / "obj_index.npy").unlink()
    with pytest.raises(CalibrationSetError, match="lacks obj_index.npy"):
        load_calibration_set(tmp_path / "calib", S)


def _frames(folder: Path, n: int) -> list[np.ndarray]:
    folder.mkdir()
    images = []
    for i in range(n):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:] = (10 + 40 * i, 100, 200)  # BGR, a different blue per frame
        cv2.imwrite(str(folder / f"frame_{i}.png"), img)
        images.append(img)
    return images


def _normalized_rgb(bgr) -> np.ndarray:
    rgb = np.asarray(bgr[::-1], dtype=np.float64) / 255.0
    return (rgb - np.asarray(MEAN)) / np.asarray(STD)


def test_build_from_image_folder_uses_runtime_preprocessing(tmp_path: Path) -> None:
    imgs = _frames(tmp_path / "frames", 5)
    cs = build_from_source(tmp_path / "frames", tmp_path / "calib", META)
    assert len(cs) == 5 and cs.images.shape == (5, 3, S, S)
    # Whole-frame crops spread over the model's objects.
    assert cs.obj_index.tolist() == [0, 1, 0, 1, 0]
    # Colour order (RGB) and normalization of the crops' centre pixel, per frame (the square
    # around a 64x48 frame pads 8 px rows top and bottom with black).
    for i, img in enumerate(imgs):
        assert np.allclose(cs.images[i, :, S // 2, S // 2], _normalized_rgb(img[0, 0]), atol=1e-5)
        assert np.allclose(cs.images[i, :, 0, S // 2], -np.asarray(MEAN) / np.asarray(STD), atol=1e-5)
    assert "5 whole-frame crops from 5 frames" in cs.source
    assert load_calibration_set(tmp_path / "calib", S, expected_mean=MEAN, expected_std=STD,
                                expected_colour="RGB").sha256 == cs.sha256

    cs2 = build_from_source(tmp_path / "frames", tmp_path / "calib2", META, every=2, max_items=2)
    assert len(cs2) == 2
    assert np.array_equal(cs2.images, cs.images[[0, 2]])


def test_build_with_boxes(tmp_path: Path) -> None:
    # Gradient frames (blue = 3 x, green = 5 y): a crop's centre pixel tells where it was cut.
    folder = tmp_path / "frames"
    folder.mkdir()
    ys, xs = np.mgrid[0:48, 0:64]
    for i in range(4):
        img = np.stack([3 * xs, 5 * ys, np.full_like(xs, 20 + 40 * i)], -1).astype(np.uint8)
        cv2.imwrite(str(folder / f"frame_{i}.png"), img)
    boxes = BoxSchedule({
        0: [Detection(7, (10.0, 10.0, 20.0, 20.0)), Detection(3, (30.0, 5.0, 16.0, 24.0))],
        2: [Detection(3, (0.0, 0.0, 64.0, 48.0))],
    })
    cs = build_from_source(folder, tmp_path / "calib", META, boxes=boxes)
    assert cs.obj_index.tolist() == [1, 0, 0]  # model indices of objects 7, 3, 3
    # box centres (20, 20), (38, 17) in frame 0 and (32, 24) in frame 2
    for k, (cx, cy, red) in enumerate([(20, 20, 20), (38, 17, 20), (32, 24, 100)]):
        want = _normalized_rgb(np.array([3 * cx, 5 * cy, red], np.uint8))
        assert np.allclose(cs.images[k, :, S // 2, S // 2], want, atol=1e-5), k
    assert "3 detection crops" in cs.source
    with pytest.raises(CalibrationSetError, match="no crops"):
        build_from_source(tmp_path / "frames", tmp_path / "none", META,
                          boxes=BoxSchedule({9: [Detection(3, (0.0, 0.0, 8.0, 8.0))]}))
