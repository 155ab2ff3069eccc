"""Online crops: the pixels the runtime would cut from the same frame, labels that match the
image, seeded items, and the trainer reading them."""

import json

import numpy as np
import torch

from poselectr.data import online
from poselectr.data.dataset import denormalize
from poselectr.data.online import OnlineCropDataset, dataset_meshes, scene_distribution
from poselectr.synth.generate import scaled_linemod_k
from poselectr.synth.objects import builtin_objects
from poselectr.synth.render import Light, Placement
from poselectr.synth.scenes import SceneParams
from runtime.geometry import decode_translation, encode_rotation, square_box
from runtime.metadata import ModelMetadata, ObjectInfo
from runtime.preprocess import Preprocessor, crop

K = np.array(scaled_linemod_k(320, 240))


def _dataset(**kw):
    args = dict(length=12, K=K, width=320, height=240, objects_per_image=2, augment=False,
                scene=SceneParams(occluder_prob=0.5), seed=5)
    args.update(kw)
    return OnlineCropDataset(builtin_objects(["block", "ell", "mug"]), [4, 2, 9], **args)


def test_crops_are_the_runtime_crops_of_the_rendered_frame():
    ds = _dataset(scale_jitter=(1.2, 1.2), shift_jitter=0.0, scene=SceneParams(occluder_prob=0.0),
                  occluders=False)
    meta = ModelMetadata(input_size=128, objects=(ObjectInfo(1, "x", 0.1, False, (0, 0, 0), (1, 1, 1)),))
    pre = Preprocessor(meta)
    for i in range(6):
        item = ds[i]
        frame_rgb = ds._scene["rgb"]
        # An id render of the same objects gives the visible box (they hide each other).
        visible = ds._renderer.render(K, ds._scene["objects"], np.zeros_like(frame_rgb), Light(),
                                      [k + 1 for k in range(len(ds._scene["objects"]))]).ids
        slot = int(item["gt_index"])
        ys, xs = np.nonzero(visible == slot + 1)
        bbox = (xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min())
        np.testing.assert_allclose(item["box"].numpy(), square_box(*bbox, 1.2), atol=1e-4)
        # The runtime gets BGR frames and (x, y, w, h) boxes, and must give the same network input.
        batch, squares, _ = pre(np.ascontiguousarray(frame_rgb[..., ::-1]), [bbox])
        np.testing.assert_allclose(squares[0], item["box"].numpy(), atol=1e-4)
        np.testing.assert_allclose(batch[0], item["image"].numpy(), atol=1e-5)


def test_labels_match_the_image(monkeypatch):
    # Black backgrounds and no occluders: the crop's lit pixels are the object's own silhouette.
    monkeypatch.setattr(online, "scene_background", lambda rng, w, h, params: np.zeros((h, w, 3), np.uint8))
    ds = _dataset(objects_per_image=1, scene=SceneParams(occluder_prob=0.0), occluders=False,
                  scale_jitter=(1.1, 1.4), shift_jitter=0.1)
    for i in range(6):
        item = ds[i]
        box, R, t = item["box"].numpy().astype(np.float64), item["R"].numpy(), item["t"].numpy()
        code = item["target"].numpy()[9:]
        np.testing.assert_allclose(decode_translation(code, K, box, "site"), t, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(item["target"].numpy()[:9], encode_rotation(R, t).ravel(), atol=1e-5)
        # Re-render the labelled pose alone and cut the same box out of it.
        placement = Placement(int(item["obj_index"]), R.astype(np.float64), t.astype(np.float64))
        mask, (ox, oy) = ds._renderer.full_mask(K, placement)
        full = np.zeros((240, 320), np.uint8)
        h, w = mask.shape
        x0, y0 = max(ox, 0), max(oy, 0)
        x1, y1 = min(ox + w, 320), min(oy + h, 240)
        full[y0:y1, x0:x1] = mask[y0 - oy:y1 - oy, x0 - ox:x1 - ox]
        label = crop(full * 255, box, 128) > 127
        lit = denormalize(item["image"]).astype(int).sum(-1) > 6
        iou = (label & lit).sum() / max((label | lit).sum(), 1)
        assert iou > 0.9, (i, iou)


def test_items_are_seeded_and_epochs_differ():
    a, b = _dataset(), _dataset()
    for i in (0, 5, 3):
        torch.testing.assert_close(a[i]["image"], b[i]["image"])
    first = a[0]["image"].clone()
    a.set_epoch(1)
    assert not torch.equal(a[0]["image"], first)
    c = _dataset(seed=6)
    assert not torch.equal(c[0]["image"], first)


def test_reuse_cuts_each_object_twice_with_its_own_jitter():
    ds = _dataset(crops_per_object=2, shift_jitter=0.15)
    i0, i1 = ds[0], ds[1]
    assert int(i0["obj_index"]) == int(i1["obj_index"]) and torch.equal(i0["R"], i1["R"])
    assert not torch.equal(i0["box"], i1["box"])
    assert int(ds[2]["scene_id"]) == 0 and int(ds[4]["scene_id"]) == 1


def test_dataset_meshes_and_scene_distribution_of_a_synth_root(small_bop):
    ids, meshes = dataset_meshes(small_bop)
    info = json.loads((small_bop / "synth_info.json").read_text())
    assert ids == [o["obj_id"] for o in info["objects"]] and [m.name for m in meshes] == ["block", "can", "ell"]
    params, K_root, w, h, per_image = scene_distribution(small_bop)
    assert (w, h, per_image) == (320, 240, 2)
    np.testing.assert_allclose(K_root, K)


def test_online_training_through_the_cli(small_bop, tmp_path, capsys, monkeypatch):
    import poselectr.data.online as online
    from poselectr.checkpoint import load_checkpoint
    from poselectr.cli import main

    made = []

    class Spy(online.OnlineCropDataset):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(online, "OnlineCropDataset", Spy)
    out = tmp_path / "run"
    args = ["train", "--data", str(small_bop), "--online", "16", "--epochs", "1", "--batch-size", "4",
            "--workers", "0", "--threads", "1", "--no-progress", "--val-limit", "8", "--patience", "0",
            "--backbone", "efficientnet_lite0", "--online-max-faces", "3000", "--crop-scale-jitter", "1.1",
            "1.3", "--crop-shift-jitter", "0.05", "--out", str(out)]
    assert main(args) == 0
    assert "meshes decimated to at most 3000 faces" in capsys.readouterr().out
    (ds,) = made  # the crops are jittered as asked, and the checkpoint says how
    assert ds.scale_jitter == (1.1, 1.3) and ds.shift_jitter == 0.05
    assert max(len(mesh.faces) for mesh in ds.meshes) <= 3000
    ck = load_checkpoint(out / "last.pt")
    tc = ck["config_obj"].train
    assert tc.crop_scale_jitter == (1.1, 1.3) and tc.crop_shift_jitter == 0.05
    assert ck["config_obj"].train.loss.kind == "pm" and ck["config_obj"].model.backbone == "efficientnet_lite0"
    assert len(ck["history"]) == 1 and np.isfinite(ck["history"][0]["loss"])


def test_bad_online_flags_are_one_line_errors(small_bop, tmp_path, capsys):
    from poselectr.cli import main

    base = ["train", "--data", str(small_bop), "--out", str(tmp_path / "r"), "--workers", "0",
            "--no-progress"]
    assert main([*base, "--online", "-3"]) == 2
    assert "--online takes a number of crops per epoch" in capsys.readouterr().err
    assert main([*base, "--online", "8", "--online-reuse", "0"]) == 2
    assert "--online-reuse" in capsys.readouterr().err
    assert main([*base, "--online-max-faces", "3000"]) == 2
    assert "only applies with --online" in capsys.readouterr().err
    assert main([*base, "--crop-scale-jitter", "1.5", "1.0"]) == 2
    assert "crop scale jitter needs 0 < low <= high" in capsys.readouterr().err
    assert main([*base, "--crop-shift-jitter", "-0.1"]) == 2
    assert "crop shift jitter is a fraction" in capsys.readouterr().err


def test_coordinate_head_trains_online_and_stays_out_of_the_deployed_model(small_bop, tmp_path, capsys):
    from poselectr.checkpoint import load_checkpoint, model_from_checkpoint
    from poselectr.cli import main
    from poselectr.models.coord_head import PREFIX

    out = tmp_path / "run"
    base = ["train", "--data", str(small_bop), "--online", "16", "--batch-size", "4",
            "--steps-per-epoch", "2", "--workers", "0", "--threads", "1", "--no-progress",
            "--val-limit", "8", "--patience", "0", "--backbone", "efficientnet_lite0"]
    args = [*base, "--epochs", "2", "--coord-weight", "0.5", "--out", str(out)]
    assert main([*args, "--time-budget", "1e-9"]) == 0  # stops after one step: resume goes on
    assert main([*args, "--resume"]) == 0
    last = load_checkpoint(out / "last.pt")
    head = {k for k in last["model"] if k.startswith(PREFIX)}
    assert head and last["config_obj"].train.coord_weight == 0.5
    h = last["history"]
    assert len(h) == 2 and all(0 < e["loss_coord"] < 10 and e["loss_visible"] > 0 for e in h)
    # best.pt is the deployable network alone; last.pt loads for evaluation too
    assert not [k for k in load_checkpoint(out / "best.pt")["model"] if k.startswith(PREFIX)]
    model, _, _ = model_from_checkpoint(out / "last.pt")
    assert model.coord_head is None
    # a next stage without the head starts from that run's weights
    nxt = tmp_path / "next"
    assert main([*base, "--epochs", "1", "--init", str(out / "last.pt"), "--out", str(nxt)]) == 0
    # resuming with another head choice is refused in one line, as is the head without --online
    capsys.readouterr()
    assert main([*base, "--epochs", "2", "--out", str(out), "--resume"]) == 2
    assert "resume with it or a new --out" in capsys.readouterr().err
    assert main(["train", "--data", str(small_bop), "--coord-weight", "1", "--workers", "0",
                 "--out", str(tmp_path / "x")]) == 2
    assert "--coord-weight needs --online" in capsys.readouterr().err
