import json

import numpy as np
import pytest

from poselectr.cli import main
from poselectr.evaluate import PoseRecord, markdown_table, score
from runtime.metadata import ObjectInfo

OBJS = [ObjectInfo(1, "box", 0.1, False, (-0.05,) * 3, (0.1,) * 3),
        ObjectInfo(2, "can", 0.1, True, (-0.05,) * 3, (0.1,) * 3)]


def _rec(obj_id, dt):
    t = np.array([0.0, 0.0, 0.5])
    return PoseRecord(obj_id, 0, 0, np.eye(3), t + dt, np.eye(3), t)


def test_score_counts_poses_within_a_tenth_of_the_diameter():
    pts = {1: np.random.default_rng(0).normal(size=(200, 3)) * 0.03, 2: np.zeros((1, 3))}
    recs = [_rec(1, [0.009, 0, 0]), _rec(1, [0.011, 0, 0]), _rec(2, [0, 0, 0.002])]
    s = score(recs, OBJS, pts)
    assert s["per_object"]["box"]["add_or_adds"] == pytest.approx(50.0)
    assert s["per_object"]["can"]["add_or_adds"] == 100.0 and s["per_object"]["can"]["symmetric"]
    assert s["mean"]["add_or_adds"] == pytest.approx(75.0)
    assert "| **mean** | 3 | 75.0 |" in markdown_table(s)


def test_symmetric_objects_are_scored_with_adds_and_the_others_with_add():
    # A ring of points about z: turning it 90 deg about z moves every point (ADD fails) but onto
    # another point of the ring (ADD-S passes). The same pose on the asymmetric object fails.
    ang = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    ring = np.c_[0.05 * np.cos(ang), 0.05 * np.sin(ang), np.zeros_like(ang)]
    turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    t = np.array([0.0, 0.0, 0.5])
    recs = [PoseRecord(1, 0, 0, turn, t, np.eye(3), t), PoseRecord(2, 0, 0, turn, t, np.eye(3), t)]
    s = score(recs, OBJS, {1: ring, 2: ring})
    assert s["per_object"]["box"]["add_or_adds"] == 0.0
    assert s["per_object"]["can"]["add_or_adds"] == 100.0


def test_instances_without_an_estimate_count_as_failures():
    pts = {1: np.random.default_rng(0).normal(size=(200, 3)) * 0.03, 2: np.zeros((1, 3))}
    s = score([_rec(1, [0.001, 0, 0])], OBJS, pts, misses={1: 1, 2: 2})
    box, can = s["per_object"]["box"], s["per_object"]["can"]
    assert (box["n"], box["missed"], box["add_or_adds"]) == (2, 1, 50.0)
    assert (can["n"], can["missed"], can["add_or_adds"]) == (2, 2, 0.0)  # no estimate at all
    assert s["mean"]["n"] == 4 and s["mean"]["missed"] == 3
    assert len(s["errors"][1]) == 1  # the errors are the estimates' only
    with pytest.raises(ValueError, match="does not know"):
        score([], OBJS, pts, misses={7: 1})


def test_train_eval_ablate_cli(small_bop, tmp_path, capsys):
    flags = ["--batch-size", "4", "--steps-per-epoch", "2", "--epochs", "1", "--workers", "0",
             "--no-progress", "--val-limit", "4"]
    out = tmp_path / "abl"
    assert main(["ablate", "--data", str(small_bop), "--variants", "full,no-attention",
                 "--out", str(out), "--minutes", "5", "--", *flags]) == 0
    table = (out / "ablation.md").read_text()
    assert "PoseLecTr* (no spatial attention)" in table and "| PoseLecTr |" in table
    ev = tmp_path / "ev"
    assert main(["eval", "--checkpoint", str(out / "full" / "last.pt"), "--data", str(small_bop),
                 "--out", str(ev), "--bop-csv", str(ev / "r.csv")]) == 0
    summary = json.loads((ev / "eval.json").read_text())
    assert set(summary["per_object"]) == {"block", "can", "ell"}
    assert (ev / "accuracy_vs_threshold.png").stat().st_size > 1000
    assert (ev / "r.csv").read_text().startswith("scene_id,im_id,obj_id,score,R,t,time")

    # A detector that never finds the block: its instances count as failures, the others as before.
    from poselectr.data.bop import BopReader

    reader = BopReader(small_bop)
    dets = [{"scene_id": i.scene_id, "image_id": i.im_id, "category_id": i.obj_id, "score": 1.0,
             "bbox": [float(v) for v in i.bbox_visib]}
            for i in reader.instances("test") if reader.objects[i.obj_id].name != "block"]
    (ev / "dets.json").write_text(json.dumps(dets))
    assert main(["eval", "--checkpoint", str(out / "full" / "last.pt"), "--data", str(small_bop),
                 "--detections", str(ev / "dets.json"), "--out", str(ev / "det")]) == 0
    with_dets = json.loads((ev / "det" / "eval.json").read_text())
    block = with_dets["per_object"]["block"]
    assert block["missed"] == block["n"] == summary["per_object"]["block"]["n"] and block["add_or_adds"] == 0.0
    for name in ("can", "ell"):
        assert with_dets["per_object"][name]["add_or_adds"] == summary["per_object"][name]["add_or_adds"]
    assert "had no detection" in capsys.readouterr().out
    assert summary["test_time_crops"] == 1
    # five crops: the same instances, a file that says so, and a table title that does too
    assert main(["eval", "--checkpoint", str(out / "full" / "last.pt"), "--data", str(small_bop),
                 "--out", str(ev / "tta"), "--test-time-crops", "5", "--batch-size", "3"]) == 0
    tta = json.loads((ev / "tta" / "eval.json").read_text())
    assert tta["test_time_crops"] == 5 and tta["mean"]["n"] == summary["mean"]["n"]
    cap = capsys.readouterr()
    assert "5 test-time crops" in cap.out
    n = tta["mean"]["n"]  # minutes per split with test-time crops: a progress bar, counted in crops
    assert "eval: 100%" in cap.err and f"{n}/{n}" in cap.err
    # turned crops: the checkpoint says it was trained on every roll (small_bop's uniform views);
    # one that does not say is refused before anything is scored
    from poselectr.checkpoint import load_checkpoint, save_checkpoint

    ck = load_checkpoint(out / "full" / "last.pt")
    assert ck["camera_roll"] == [-180.0, 180.0]
    assert main(["eval", "--checkpoint", str(out / "full" / "last.pt"), "--data", str(small_bop),
                 "--out", str(ev / "turns"), "--test-time-crops", "4", "--batch-size", "3"]) == 0
    assert json.loads((ev / "turns" / "eval.json").read_text())["test_time_crops"] == 4
    del ck["camera_roll"], ck["format"], ck["config_obj"]
    save_checkpoint(ev / "unknown.pt", ck)
    capsys.readouterr()
    assert main(["eval", "--checkpoint", str(ev / "unknown.pt"), "--data", str(small_bop),
                 "--out", str(ev / "refused"), "--test-time-crops", "4"]) == 2
    err = capsys.readouterr().err
    assert "unknown.pt does not record the camera rolls it was trained on" in err and "--test-time-crops 5" in err
    assert not (ev / "refused").exists()


def test_exclude_selection_scores_exactly_the_crops_the_trainer_did_not_validate_on(small_bop):
    from poselectr.data.dataset import fixed_subset
    from poselectr.evaluate import evaluation_set
    from runtime.errors import PoselectrError

    objs = [ObjectInfo(i, n, 0.1, False, (-0.05,) * 3, (0.1,) * 3) for i, n in ((1, "block"), (2, "can"), (3, "ell"))]

    def keys(es):
        return [(i.scene_id, i.im_id, i.gt_index) for i in es.dataset.instances]

    def crops(**kw):
        return evaluation_set(small_bop, "train", objs, 64, "site", "allocentric", **kw)

    whole = keys(crops())
    selected = {whole[i] for i in fixed_subset(len(whole), 10)}  # what `train --val-limit 10` validates on
    rest = keys(crops(exclude_selection=10))
    assert len(rest) == len(whole) - 10 and not selected & set(rest)
    assert set(rest) | selected == set(whole)
    assert len(keys(crops(exclude_selection=10, limit=5))) == 5
    with pytest.raises(PoselectrError, match="leaves no crop"):
        crops(exclude_selection=len(whole))


@pytest.mark.parametrize("n", [4, 5])
def test_test_time_crops_average_the_poses_of_the_shifted_or_turned_crops(small_bop, n):
    from poselectr.evaluate import evaluation_set
    from runtime.geometry import decode_translation
    from runtime.test_time_crops import combine_poses, unturn

    objs = [ObjectInfo(i, name, 0.1, False, (-0.05,) * 3, (0.1,) * 3)
            for i, name in ((1, "block"), (2, "can"), (3, "ell"))]
    fed = []

    def predictor(images, index, geometry):  # each crop's own pose, from its pixels
        fed.append(len(images))
        codes = np.stack([images.mean(axis=(1, 2, 3)) * 0.01, images[:, 0].mean(axis=(1, 2)) * 0.01,
                          np.ones(len(images))], axis=1)
        a = images[:, :, :8].mean(axis=(1, 2, 3))  # the top rows: a turn shows other pixels there
        c, s_ = np.cos(a), np.sin(a)
        z, o = np.zeros_like(a), np.ones_like(a)
        rot = np.stack([c, -s_, z, s_, c, z, z, z, o], axis=1)
        return np.concatenate([rot, codes], axis=1).astype(np.float32)

    one = evaluation_set(small_bop, "test", objs, 64, "site", "egocentric", limit=6)
    many = evaluation_set(small_bop, "test", objs, 64, "site", "egocentric", limit=6, test_time_crops=n)
    r1, rn = one.predict(predictor, batch_size=4), many.predict(predictor, batch_size=4)
    assert fed[-2:] == [4 * n, 2 * n]  # 6 instances x n crops, in batches of 4 instances
    for b, (a, e) in enumerate(zip(r1, rn)):
        item = many.dataset[b]
        images = np.concatenate([item["image"].numpy()[None], item["tta_image"].numpy()])
        boxes = np.concatenate([item["box"].numpy()[None], item["tta_box"].numpy()])
        out = predictor(images, None, None)
        Ks = np.broadcast_to(item["K"].numpy(), (n, 3, 3))
        ts = decode_translation(out[:, 9:], Ks, boxes, "site")
        Rs, ts = unturn(out[:, :9].reshape(n, 3, 3), ts, Ks, boxes, n)  # turned crops: turned back
        if n == 5:
            z = np.exp(np.log(ts[:, 2]).mean())
            np.testing.assert_allclose(e.t_est, np.append((ts[:, :2] / ts[:, 2:]).mean(axis=0) * z, z), rtol=1e-5)
        R_mean, t_mean = combine_poses(Rs, ts, n)
        np.testing.assert_allclose(e.t_est, t_mean[0], rtol=1e-5)
        np.testing.assert_allclose(e.R_est, R_mean[0], atol=1e-5)
        np.testing.assert_allclose(a.R_est, out[0, :9].reshape(3, 3), atol=1e-5)  # one crop: the nominal's
        np.testing.assert_allclose(a.t_est, ts[0], rtol=1e-5)  # one crop: the nominal's pose
