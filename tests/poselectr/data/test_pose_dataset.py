"""The torch Dataset of object crops: shapes, targets that decode back to the pose, jitter, loading."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from poselectr.data.augment import ColorAugment
from poselectr.data.dataset import IMAGENET_MEAN, IMAGENET_STD, PoseCropDataset, denormalize, worker_init_fn
from runtime.errors import PoselectrError
from runtime.geometry import decode_rotation, decode_translation, project_points


def test_items_have_the_documented_shapes(tiny_root: Path) -> None:
    ds = PoseCropDataset(tiny_root, "train", input_size=64, min_visib=0.0)
    assert ds.obj_ids == [1, 2]
    item = ds[0]
    assert item["image"].shape == (3, 64, 64) and item["image"].dtype == torch.float32
    assert item["target"].shape == (12,) and item["target"].dtype == torch.float32
    assert item["R"].shape == (3, 3) and item["t"].shape == (3,) and item["K"].shape == (3, 3)
    assert item["box"].shape == (3,)
    assert item["obj_index"].dtype == torch.int64
    assert int(item["obj_index"]) == ds.obj_ids.index(int(item["obj_id"]))
    for key in ("scene_id", "im_id", "gt_index"):
        assert item[key].dtype == torch.int64
    # ImageNet normalization: values come from [0, 1] pixels.
    lo = (0 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    hi = (1 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    per_channel = item["image"].reshape(3, -1)
    assert np.all(per_channel.min(1).values.numpy() >= lo - 1e-5)
    assert np.all(per_channel.max(1).values.numpy() <= hi + 1e-5)


@pytest.mark.parametrize("rotation", ["egocentric", "allocentric"])
@pytest.mark.parametrize("mode", ["site", "absolute"])
def test_target_decodes_back_to_the_pose(tiny_root: Path, mode: str, rotation: str) -> None:
    for train in (False, True):
        ds = PoseCropDataset(tiny_root, "train", input_size=64, translation=mode, rotation=rotation,
                             train=train, seed=1, min_visib=0.0)
        for i in range(len(ds)):
            item = ds[i]
            tgt = item["target"].double().numpy()
            t = decode_translation(tgt[9:], item["K"].double().numpy(), item["box"].double().numpy(), mode)
            assert np.allclose(t, item["t"].double().numpy(), atol=1e-5)
            R = decode_rotation(tgt[:9].reshape(3, 3), t, rotation)
            assert np.allclose(R, item["R"].double().numpy(), atol=1e-5)
            if rotation == "allocentric" and abs(item["t"][0]) > 0.02:
                assert not np.allclose(tgt[:9].reshape(3, 3), item["R"].double().numpy(), atol=1e-3)


def test_crops_are_the_runtime_crops_pixel_for_pixel(tiny_root: Path) -> None:
    """Training crops are what the deployed runtime feeds the network for the same box: same
    colour order (RGB from BGR frames), same resampling, same normalization."""
    import cv2

    from runtime.metadata import ModelMetadata, ObjectInfo
    from runtime.preprocess import Preprocessor

    ds = PoseCropDataset(tiny_root, "train", input_size=64, min_visib=0.0)
    meta = ModelMetadata(input_size=64, objects=(ObjectInfo(1, "x", 0.1, False, (0, 0, 0), (1, 1, 1)),))
    pre = Preprocessor(meta)
    for i in range(min(len(ds), 6)):
        inst = ds.instances[i]
        frame = cv2.imread(str(inst.rgb_path), cv2.IMREAD_COLOR)
        batch, squares, _ = pre(frame, [tuple(float(v) for v in inst.bbox_visib)])
        item = ds[i]
        np.testing.assert_allclose(squares[0], item["box"].numpy(), atol=1e-4)
        np.testing.assert_allclose(batch[0], item["image"].numpy(), atol=1e-5)



@pytest.mark.parametrize("n", [4, 5])
def test_test_time_crops_are_the_runtimes_crops(tiny_root: Path, n: int) -> None:
    """`eval --test-time-crops N` scores what `run --test-time-crops N` feeds the network
    (4: the box turned; 5: shifted)."""
    import cv2

    from runtime.metadata import ModelMetadata, ObjectInfo
    from runtime.preprocess import Preprocessor

    ds = PoseCropDataset(tiny_root, "train", input_size=64, min_visib=0.0, test_time_crops=n)
    meta = ModelMetadata(input_size=64, objects=(ObjectInfo(1, "x", 0.1, False, (0, 0, 0), (1, 1, 1)),))
    pre = Preprocessor(meta)
    for i in range(min(len(ds), 3)):
        inst = ds.instances[i]
        frame = cv2.imread(str(inst.rgb_path), cv2.IMREAD_COLOR)
        batch, squares = pre.crop_boxes(pre.prepare_frame(frame), [tuple(float(v) for v in inst.bbox_visib)], n)
        item = ds[i]
        assert item["tta_image"].shape == (n - 1, 3, 64, 64)
        np.testing.assert_allclose(squares[0], item["box"].numpy(), atol=1e-4)
        np.testing.assert_allclose(squares[1:], item["tta_box"].numpy(), atol=1e-4)
        np.testing.assert_allclose(batch[0], item["image"].numpy(), atol=1e-5)
        np.testing.assert_allclose(batch[1:], item["tta_image"].numpy(), atol=1e-5)
    assert "tta_image" not in PoseCropDataset(tiny_root, "train", input_size=64, min_visib=0.0)[0]
    with pytest.raises(PoselectrError, match="test-time crops are for evaluation"):
        PoseCropDataset(tiny_root, "train", input_size=64, train=True, test_time_crops=5)

def test_crop_is_centred_on_the_object(tiny_root: Path) -> None:
    """Without jitter, the projected object origin falls inside the crop near its centre."""
    ds = PoseCropDataset(tiny_root, "train", input_size=64, min_visib=0.3)
    for i in range(len(ds)):
        inst = ds.instances[i]
        box = ds.crop_box(i)
        x, y, w, h = inst.bbox_visib
        assert box[2] == pytest.approx(1.2 * max(w, h))
        assert box[:2] == pytest.approx([x + w / 2, y + h / 2])
        uv = project_points(np.zeros((1, 3)), inst.R, inst.t, inst.K)[0]
        assert np.all(np.abs(uv - box[:2]) < box[2])  # the origin is within a box size


def test_train_jitter_stays_in_range_and_is_seeded(tiny_root: Path) -> None:
    ds = PoseCropDataset(tiny_root, "train", input_size=32, train=True, seed=3, min_visib=0.0)
    inst = ds.instances[0]
    x, y, w, h = inst.bbox_visib
    side = max(w, h)
    boxes = np.array([ds.crop_box(0, np.random.default_rng(k)) for k in range(200)])
    assert np.all((boxes[:, 2] >= 1.0 * side - 1e-9) & (boxes[:, 2] <= 1.5 * side + 1e-9))
    assert np.all(np.abs(boxes[:, 0] - (x + w / 2)) <= 0.15 * side + 1e-9)
    assert boxes[:, 2].std() > 0.05 * side  # it does jitter
    a, b = ds[0], ds[0]
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["box"], b["box"])
    ds.set_epoch(1)
    assert not torch.equal(ds[0]["box"], a["box"])
    test_ds = PoseCropDataset(tiny_root, "train", input_size=32, min_visib=0.0)
    assert torch.equal(test_ds[0]["box"], test_ds[0]["box"])


def test_augment_changes_colours_within_range() -> None:
    rng = np.random.default_rng(0)
    img = (rng.random((32, 32, 3)) * 255).astype(np.uint8)
    aug = ColorAugment(blur_prob=1.0, noise_prob=1.0)
    out = aug(img, np.random.default_rng(1))
    assert out.shape == img.shape and out.dtype == np.float32
    assert out.min() >= 0 and out.max() <= 1
    assert np.abs(out - img / 255.0).mean() > 0.01
    none = ColorAugment(0, 0, 0, 0, 0, (0.3, 1.5), 0, (0, 0))
    assert np.allclose(none(img, rng), img / 255.0, atol=1e-6)


def test_detections_drive_the_crops(tmp_path: Path, tiny_root: Path) -> None:
    ref = PoseCropDataset(tiny_root, "test", input_size=32, min_visib=0.0)
    dets = []
    for inst in ref.instances[:-1]:  # the last instance gets no detection
        x, y, w, h = (float(v) for v in inst.bbox_visib)
        dets.append({"scene_id": inst.scene_id, "image_id": inst.im_id, "category_id": inst.obj_id,
                     "bbox": [x + 2, y - 1, w, h], "score": 0.8, "time": 0.0})
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(dets))
    ds = PoseCropDataset(tiny_root, "test", input_size=32, min_visib=0.0, detections=path)
    assert len(ds) == len(ref) - 1 and ds.skipped["no detection"] == 1
    item = ds[0]
    x, y, w, h = (float(v) for v in ref.instances[0].bbox_visib)
    assert item["box"].numpy() == pytest.approx([x + 2 + w / 2, y - 1 + h / 2, 1.2 * max(w, h)], abs=1e-4)
    assert float(item["score"]) == pytest.approx(0.8)
    t = decode_translation(item["target"][9:].double().numpy(), item["K"].double().numpy(),
                           item["box"].double().numpy())
    assert np.allclose(t, item["t"].double().numpy(), atol=1e-5)


def test_dataloader_batches_and_bad_arguments(tiny_root: Path) -> None:
    ds = PoseCropDataset(tiny_root, "train", input_size=32, train=True, min_visib=0.0)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4, num_workers=0, worker_init_fn=worker_init_fn)))
    assert batch["image"].shape == (4, 3, 32, 32) and batch["target"].shape == (4, 12)
    assert denormalize(batch["image"][0]).shape == (32, 32, 3)
    with pytest.raises(PoselectrError, match="translation mode"):
        PoseCropDataset(tiny_root, "train", translation="metric")
    with pytest.raises(PoselectrError, match="no usable instances"):
        PoseCropDataset(tiny_root, "train", min_visib=1.01)
    sub = PoseCropDataset(tiny_root, "train", obj_ids=[2], min_visib=0.0)
    assert {i.obj_id for i in sub.instances} == {2} and int(sub[0]["obj_index"]) == 1


def test_damaged_image_is_skipped_in_training_and_an_error_in_eval(tmp_path: Path, tiny_root: Path, caplog) -> None:
    import logging
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(tiny_root, root)
    train = PoseCropDataset(root, "train", input_size=32, train=True, seed=0, min_visib=0.0)
    victim = train.instances[0].rgb_path
    victim.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with caplog.at_level(logging.WARNING, logger="poselectr.data.dataset"):
        item = train[0]
    assert item["image"].shape == (3, 32, 32)
    assert (int(item["scene_id"]), int(item["im_id"])) != (train.instances[0].scene_id, train.instances[0].im_id)
    assert train.bad_images == {str(victim)} and str(victim) in caplog.text
    evaluation = PoseCropDataset(root, "train", input_size=32, min_visib=0.0)
    with pytest.raises(PoselectrError, match="cannot decode .*000000.png"):
        evaluation[0]
