"""The BOP reader on bad data: clear errors for broken files, counted skips for unusable instances."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from poselectr.data.bop import BopReader, box_iou, load_detections
from runtime.errors import PoselectrError


@pytest.fixture()
def copy_root(tmp_path: Path, tiny_root: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(tiny_root, dst)
    return dst


def _edit_json(path: Path, fn) -> None:
    data = json.loads(path.read_text())
    path.write_text(json.dumps(fn(data)))


def test_model_points_in_metres(tiny_root: Path) -> None:
    reader = BopReader(tiny_root)
    pts = reader.model_points(2, n=500)
    assert pts.shape == (500, 3)
    # The block is 100 x 70 x 50 mm, centred: every vertex lies on its box surface.
    assert np.allclose(np.abs(pts).max(axis=0), [0.05, 0.035, 0.025], atol=1e-6)
    assert np.array_equal(pts, reader.model_points(2, n=500))  # fixed seed: same points each call
    all_v = reader.model_vertices(2)
    assert len(reader.model_points(2, n=10**7)) == len(all_v)


def test_missing_files_name_the_file(copy_root: Path) -> None:
    (copy_root / "train" / "000001" / "scene_gt_info.json").unlink()
    reader = BopReader(copy_root)
    with pytest.raises(PoselectrError, match=r"000001/scene_gt_info\.json.*calc_gt_info"):
        reader.instances("train")
    with pytest.raises(PoselectrError, match="no split 'val'.*found: test, train"):
        reader.instances("val")
    (copy_root / "models" / "models_info.json").unlink()
    with pytest.raises(PoselectrError, match=r"models_info\.json"):
        BopReader(copy_root)


def test_malformed_json_is_an_error(copy_root: Path) -> None:
    (copy_root / "train" / "000000" / "scene_camera.json").write_text("{ not json")
    with pytest.raises(PoselectrError, match=r"scene_camera\.json is not valid JSON"):
        BopReader(copy_root).instances("train")


def test_gt_and_gt_info_disagreeing_is_an_error(copy_root: Path) -> None:
    path = copy_root / "train" / "000000" / "scene_gt_info.json"
    _edit_json(path, lambda d: {**d, "1": d["1"][:1]})
    with pytest.raises(PoselectrError,
                       match=r"scene_gt_info\.json has 1 records for image 1 but .*scene_gt\.json has 2"):
        BopReader(copy_root).instances("train")


def test_unknown_object_is_an_error(copy_root: Path) -> None:
    path = copy_root / "train" / "000000" / "scene_gt.json"

    def bad(d):
        d["0"][0]["obj_id"] = 99
        return d

    _edit_json(path, bad)
    with pytest.raises(PoselectrError, match="object 99"):
        BopReader(copy_root).instances("train")


def test_unusable_instances_are_skipped_and_counted(copy_root: Path, caplog) -> None:
    sdir = copy_root / "train" / "000000"

    def degrade(d):
        d["0"][0]["visib_fract"] = 0.05  # too occluded
        d["1"][0].update(px_count_visib=0, bbox_visib=[-1, -1, -1, -1], visib_fract=0.0)  # empty mask
        return d

    _edit_json(sdir / "scene_gt_info.json", degrade)
    (sdir / "rgb" / "000002.png").unlink()  # an image lost: both of its instances go
    reader = BopReader(copy_root)
    base = BopReader(copy_root).instances("train", min_visib=0.0)
    with caplog.at_level(logging.WARNING, logger="poselectr.data.bop"):
        kept = reader.instances("train", min_visib=0.1)
    skipped = reader.last_skipped
    assert skipped["visib_fract < 0.1"] >= 1
    assert skipped["not visible (empty mask or out of view)"] >= 1
    assert skipped["image file missing"] == 2
    assert len(kept) + sum(skipped.values()) == 12
    assert len(base) < 12  # min_visib 0 still drops the empty and the image-less ones
    assert "skipped" in caplog.text and "image file missing" in caplog.text


def test_jpg_images_are_read(copy_root: Path) -> None:
    sdir = copy_root / "train" / "000000" / "rgb"
    for p in list(sdir.glob("*.png")):
        cv2.imwrite(str(p.with_suffix(".jpg")), cv2.imread(str(p)))
        p.unlink()
    insts = [i for i in BopReader(copy_root).instances("train", min_visib=0.0) if i.scene_id == 0]
    assert insts and all(i.rgb_path.suffix == ".jpg" and i.rgb_path.is_file() for i in insts)


def test_targets_select_instances(copy_root: Path) -> None:
    reader = BopReader(copy_root)
    all_test = reader.instances("test", min_visib=0.0)
    first = all_test[0]
    tpath = copy_root / "my_targets.json"
    tpath.write_text(json.dumps([{"scene_id": first.scene_id, "im_id": first.im_id, "obj_id": first.obj_id,
                                  "inst_count": 1}]))
    sel = reader.instances("test", min_visib=0.0, targets=tpath)
    assert [(i.scene_id, i.im_id, i.obj_id) for i in sel] == [(first.scene_id, first.im_id, first.obj_id)]
    assert reader.last_skipped["not in targets"] == len(all_test) - 1
    bop19 = reader.instances("test", targets=True)
    n_targets = sum(t["inst_count"] for t in json.loads((copy_root / "test_targets_bop19.json").read_text()))
    assert len(bop19) == n_targets
    tpath.write_text(json.dumps([{"scene_id": 0}]))
    with pytest.raises(PoselectrError, match="inst_count"):
        reader.instances("test", targets=tpath)


def test_detection_file_parsing(tmp_path: Path) -> None:
    p = tmp_path / "dets.json"
    p.write_text(json.dumps([
        {"scene_id": 0, "image_id": 1, "category_id": 2, "bbox": [1, 2, 3, 4], "score": 0.2, "time": 0.1},
        {"scene_id": 0, "image_id": 1, "category_id": 1, "bbox": [5, 6, 7, 8], "score": 0.9, "time": 0.1},
    ]))
    dets = load_detections(p)
    assert [d.obj_id for d in dets[(0, 1)]] == [1, 2]  # highest score first
    p.write_text(json.dumps([{"scene_id": 0, "image_id": 1, "bbox": [1, 2, 3, 4], "score": 1}]))
    with pytest.raises(PoselectrError, match="detection 0 needs .*category_id"):
        load_detections(p)
    assert box_iou(np.array([0, 0, 10, 10]), np.array([5, 0, 10, 10])) == pytest.approx(50 / 150)
    assert box_iou(np.array([0, 0, 1, 1]), np.array([5, 5, 1, 1])) == 0.0
