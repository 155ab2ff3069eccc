"""Training runs, checkpoints atomically, resumes exactly, and runs under torchrun (2 procs)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from poselectr.checkpoint import load_checkpoint, model_from_checkpoint
from poselectr.cli import main
from runtime.errors import PoselectrError

TRAIN = ["train", "--epochs", "2", "--batch-size", "4", "--steps-per-epoch", "3", "--workers", "0",
         "--threads", "1", "--no-progress", "--val-limit", "8", "--checkpoint-every", "1",
         "--patience", "0"]


def _history(out: Path) -> list[dict]:
    return load_checkpoint(out / "last.pt")["history"]


def _losses(h):
    return [(e["epoch"], round(e["loss"], 6), round(e["val_rot_err_deg"], 4)) for e in h]


def test_train_writes_checkpoints_log_and_curves(small_bop, tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out)]) == 0
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    # the summary names the epoch best.pt holds
    best_epoch = load_checkpoint(out / "best.pt")["epoch"]
    assert f"(epoch {best_epoch} of 2 epochs run)" in capsys.readouterr().out
    assert (out / "curves.png").stat().st_size > 1000
    model, cfg, ckpt = model_from_checkpoint(out / "best.pt")
    assert cfg.model.num_objects == 3 and [o["obj_id"] for o in ckpt["objects"]] == [1, 2, 3]
    assert ckpt["camera_roll"] == [-180.0, 180.0]  # small_bop's renders: uniform rotations
    assert not list(out.glob(".*.tmp"))  # no temporary files left behind


def test_budget_reached_at_an_epochs_last_step_still_validates_that_epoch(small_bop, tmp_path):
    # A complete epoch cut off unvalidated would be lost to best.pt (the shipped stage 2 once
    # ran out at the last step of its sixth epoch and kept the fifth).
    out = tmp_path / "cut"
    one_step = [*TRAIN, "--steps-per-epoch", "1"]
    assert main([*one_step, "--data", str(small_bop), "--out", str(out), "--time-budget", "1e-9"]) == 0
    assert [json.loads(x)["epoch"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1]
    assert load_checkpoint(out / "best.pt")["epoch"] == 1
    ck = load_checkpoint(out / "last.pt")
    assert (ck["epoch"], ck["step_in_epoch"]) == (1, 0)  # epoch 2 not started


def test_summary_names_the_epoch_best_pt_holds():
    from poselectr.commands.train import best_summary

    history = [{"epoch": 1, "val_add_or_adds": 5.0}, {"epoch": 2, "val_add_or_adds": 38.9},
               {"epoch": 3, "val_add_or_adds": 37.1}, {"epoch": 4, "val_add_or_adds": 38.9}]
    assert best_summary(38.9, history, 4) == "best validation ADD(-S) 0.1d: 38.9% (epoch 2 of 4 epochs run)"
    assert best_summary(0.0, [], 0) == "best validation ADD(-S) 0.1d: 0.0% (0 epochs run)"


def test_resume_mid_epoch_matches_uninterrupted_run(small_bop, tmp_path):
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(full)]) == 0
    # A time budget of ~0 stops right after the first step, as a kill after a checkpoint would.
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(cut), "--time-budget", "1e-9"]) == 0
    ck = load_checkpoint(cut / "last.pt")
    assert (ck["epoch"], ck["step_in_epoch"]) == (0, 1)
    # the budget counts over the whole run: resumed with the same budget, it is already spent
    assert ck["elapsed_s"] > 0
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(cut), "--resume", "--time-budget", "1e-9"]) == 0
    assert (load_checkpoint(cut / "last.pt")["step_in_epoch"]) == 1
    # ... and with a hair more than was spent, one more step uses it up
    more = f"{(ck['elapsed_s'] + 1e-6) / 60:.12f}"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(cut), "--resume", "--time-budget", more]) == 0
    assert (load_checkpoint(cut / "last.pt")["step_in_epoch"]) == 2
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(cut), "--resume"]) == 0
    assert _losses(_history(cut)) == _losses(_history(full))
    a = load_checkpoint(full / "last.pt")["model"]
    b = load_checkpoint(cut / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_finished_run_is_not_overwritten_without_asking(small_bop, tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out), "--epochs", "1"]) == 0
    best = (out / "best.pt").read_bytes()
    capsys.readouterr()
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out), "--epochs", "1"]) == 2
    err = capsys.readouterr().err
    assert "already holds a run (last.pt, best.pt); pass --resume" in err and "--overwrite" in err
    assert (out / "best.pt").read_bytes() == best
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out), "--epochs", "1", "--overwrite",
                 "--seed", "5"]) == 0
    assert (out / "best.pt").read_bytes() != best
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out / "best.pt")]) == 2
    assert "is a file; give a folder" in capsys.readouterr().err


def test_resume_without_checkpoint_and_bad_checkpoint_are_clear(small_bop, tmp_path, capsys):
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(tmp_path / "x"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(PoselectrError, match="not a readable poselectr checkpoint"):
        load_checkpoint(bad)
    torch.save({"format": "poselectr-checkpoint-1", "config": {"preset": "edge"}}, bad)
    with pytest.raises(PoselectrError, match="unreadable config"):
        load_checkpoint(bad)


def test_checkpoint_of_other_preset_is_refused(small_bop, tmp_path):
    out = tmp_path / "run"
    main([*TRAIN, "--data", str(small_bop), "--out", str(out), "--epochs", "1"])
    with pytest.raises(PoselectrError, match="'edge' checkpoint but preset 'paper'"):
        load_checkpoint(out / "last.pt", expect_preset="paper")


def test_init_starts_from_a_checkpoint_with_a_fresh_schedule(small_bop, tmp_path, capsys):
    first, second = tmp_path / "first", tmp_path / "second"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(first), "--epochs", "1"]) == 0
    start = load_checkpoint(first / "best.pt")["model"]
    # zero steps of training: the second stage's weights are exactly the first stage's
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(second), "--epochs", "1",
                 "--init", str(first / "best.pt"), "--lr", "0", "--pm-rotation", "raw"]) == 0
    ck = load_checkpoint(second / "last.pt")
    # (BatchNorm statistics move in train mode even at lr 0: compare the weights)
    assert all(torch.equal(ck["model"][k], v) for k, v in start.items()
               if "running" not in k and "num_batches" not in k)
    assert ck["config_obj"].train.init == str(first / "best.pt")
    assert ck["config_obj"].train.loss.project_rotation is False
    assert [e["epoch"] for e in ck["history"]] == [1]  # its own schedule, from epoch 1
    # a checkpoint of another model is refused in one line
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(tmp_path / "x"), "--epochs", "1",
                 "--init", str(first / "best.pt"), "--backbone", "resnet18"]) == 2
    assert "different model" in capsys.readouterr().err


def test_init_grows_the_fine_features_branch_from_zero_and_refuses_to_drop_it(small_bop, tmp_path, capsys):
    from poselectr.models.poselectr import FINE_PREFIX

    first, second = tmp_path / "first", tmp_path / "second"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(first), "--epochs", "1"]) == 0
    start = load_checkpoint(first / "best.pt")["model"]
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(second), "--epochs", "1", "--fine-features",
                 "--init", str(first / "best.pt"), "--lr", "0", "--pm-rotation", "raw"]) == 0
    ck = load_checkpoint(second / "last.pt")
    assert ck["config_obj"].model.fine_features
    assert all(torch.equal(ck["model"][k], v) for k, v in start.items()
               if "running" not in k and "num_batches" not in k)
    fine = {k: v for k, v in ck["model"].items() if k.startswith(FINE_PREFIX)}
    assert list(fine) == ["fine_proj.weight"] and not fine["fine_proj.weight"].any()
    # a model with the branch cannot start one without it: its weights would be lost
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(tmp_path / "x"), "--epochs", "1",
                 "--init", str(second / "last.pt")]) == 2
    assert "different model" in capsys.readouterr().err


def test_crop_geometry_grows_from_zero_trains_on_the_crops_geometry_and_is_evaluated_with_it(small_bop, tmp_path,
                                                                                              capsys):
    from poselectr.evaluate import evaluation_set, objects_from_checkpoint, torch_predictor
    from runtime.geometry import crop_geometry

    first, second = tmp_path / "first", tmp_path / "second"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(first), "--epochs", "1"]) == 0
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(second), "--epochs", "1", "--crop-geometry",
                 "--init", str(first / "best.pt"), "--lr", "1e-3"]) == 0
    model, cfg, ck = model_from_checkpoint(second / "last.pt")
    assert cfg.model.crop_geometry
    # the trainer fed each crop's geometry: its weights left zero (a zero input leaves them there)
    assert model.head.geometry.weight.abs().min() > 0
    # evaluation hands each crop's geometry to the model
    m = cfg.model
    crops = evaluation_set(small_bop, "test", objects_from_checkpoint(ck), m.input_size, m.translation, m.rotation)
    predictor = torch_predictor(model)
    (b,) = list(crops.batches(64))[:1]
    records = crops.predict(predictor)
    with torch.inference_mode():
        out = model(torch.from_numpy(b["image"]), torch.from_numpy(b["obj_index"]),
                    torch.from_numpy(crop_geometry(b["K"], b["box"]))).numpy()
        blind = model(torch.from_numpy(b["image"]), torch.from_numpy(b["obj_index"]),
                      torch.zeros(len(out), 3)).numpy()
    from runtime.geometry import decode_pose

    R, t = decode_pose(out, b["K"], b["box"], m.translation, m.rotation)
    assert np.allclose([r.t_est for r in records[:len(t)]], t, atol=1e-6)
    R0, t0 = decode_pose(blind, b["K"], b["box"], m.translation, m.rotation)
    assert np.abs(t0 - t).max() > 1e-6
    # a model with the input cannot start one without it: its weights would be lost
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(tmp_path / "x"), "--epochs", "1",
                 "--init", str(second / "last.pt")]) == 2
    assert "different model" in capsys.readouterr().err


def test_fresh_lr_mult_trains_what_the_warm_start_grew_at_its_own_rate_and_resumes(small_bop, tmp_path, capsys):
    first, second = tmp_path / "first", tmp_path / "second"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(first), "--epochs", "1"]) == 0
    grow = [*TRAIN, "--data", str(small_bop), "--out", str(second), "--crop-geometry", "--init",
            str(first / "best.pt"), "--lr", "1e-4", "--lr-decay", "0.5", "--fresh-lr-mult", "20"]
    assert main([*grow, "--epochs", "1"]) == 0
    ck = load_checkpoint(second / "last.pt")
    assert ck["fresh_params"] == ["head.geometry.weight"]
    base, boosted = ck["optimizer"]["param_groups"]
    assert len(boosted["params"]) == 1 and boosted["lr"] == pytest.approx(20 * base["lr"])
    assert base["lr"] == pytest.approx(1e-4 * 0.5)  # after one epoch's decay, as the one group before
    # the grown weights moved at 20x the rate: further than any trained tensor's by the same steps
    moved = ck["model"]["head.geometry.weight"].abs().max()
    assert moved > 5e-3
    # resumes with the same groups; a different multiplier is refused
    assert main([*grow, "--epochs", "2", "--resume"]) == 0
    assert load_checkpoint(second / "last.pt")["epoch"] == 2
    assert main([*grow[:-1], "5", "--epochs", "3", "--resume"]) == 2
    assert "--fresh-lr-mult" in capsys.readouterr().err


def test_init_from_a_model_of_other_objects_keeps_all_but_the_output_layer(small_bop, tmp_path):
    from dataclasses import replace

    from poselectr.models import build_model
    from poselectr.warm_start import init_from_checkpoint

    first = tmp_path / "first"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(first), "--epochs", "1"]) == 0
    ck = load_checkpoint(first / "best.pt")
    cfg = replace(ck["config_obj"], model=replace(ck["config_obj"].model, num_objects=5))
    model = build_model(cfg.model)
    fresh_out = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("head.out.")}
    assert init_from_checkpoint(model, cfg, first / "best.pt") == ["head.out.bias", "head.out.weight"]
    state = model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in ck["model"].items() if not k.startswith("head.out."))
    assert all(torch.equal(state[k], v) for k, v in fresh_out.items())  # identity-pose start kept
    other = replace(cfg, model=replace(cfg.model, dim=cfg.model.dim * 2))
    with pytest.raises(PoselectrError, match="different model"):
        init_from_checkpoint(build_model(other.model), other, first / "best.pt")


def test_init_grows_the_input_and_resamples_only_the_heads_node_layer(small_bop, tmp_path):
    from poselectr.models.head import NODE_WEIGHT_KEY, resample_node_weights

    first, grown = tmp_path / "first", tmp_path / "grown"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(first), "--epochs", "1"]) == 0
    old = load_checkpoint(first / "best.pt")
    size = old["config_obj"].model.input_size
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(grown), "--epochs", "1",
                 "--input-size", str(size + 32), "--init", str(first / "best.pt"), "--lr", "0"]) == 0
    new = load_checkpoint(grown / "last.pt")
    assert new["config_obj"].model.input_size == size + 32
    a, b = old["config_obj"].model.grid_size(), new["config_obj"].model.grid_size()
    assert (a, b) == (size // 32, (size + 32) // 32)
    torch.testing.assert_close(new["model"][NODE_WEIGHT_KEY],
                               resample_node_weights(old["model"][NODE_WEIGHT_KEY], a, b))
    # the graph block's constants are the new grid's, every other tensor is the old model's
    polys = [k for k in new["model"] if k.endswith(".polynomials")]
    assert polys and all(new["model"][k].shape[-1] == b * b for k in polys)
    assert all(torch.equal(new["model"][k], v) for k, v in old["model"].items()
               if k != NODE_WEIGHT_KEY and k not in polys and "running" not in k and "num_batches" not in k)


def test_torchrun_two_cpu_processes(small_bop, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
           "-m", "poselectr.cli", *TRAIN, "--epochs", "1", "--data", str(small_bop), "--out", str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    h = _history(out)
    assert len(h) == 1 and h[0]["epoch"] == 1
    # both ranks ended with the same weights, each on its own half (`_check_ranks` raises if not)
    assert re.search(r"ddp: 2 ranks hold identical weights; each read its own (\d+) of (\d+) crops",
                     proc.stderr + proc.stdout)
    got = re.search(r"each read its own (\d+) of (\d+) crops", proc.stderr + proc.stdout)
    assert int(got.group(1)) == int(got.group(2)) // 2


def test_early_stopping_and_lr_decay(small_bop, tmp_path, monkeypatch):
    import poselectr.train as train_mod

    scores = iter([10.0, 12.0, 11.0, 9.0, 30.0, 30.0])  # best at epoch 2, then 2 epochs worse
    monkeypatch.setattr(train_mod, "validate", lambda *a, **k: {
        "add_or_adds": next(scores), "rot_err_deg_median": 1.0, "trans_err_mm_median": 1.0})
    out = tmp_path / "run"
    i = TRAIN.index("--patience")
    flags = TRAIN[:i] + TRAIN[i + 2:]
    assert main([*flags, "--data", str(small_bop), "--out", str(out), "--epochs", "6",
                 "--patience", "2", "--lr", "1e-3", "--lr-decay", "0.5"]) == 0
    h = _history(out)
    assert [e["epoch"] for e in h] == [1, 2, 3, 4]  # stopped: epochs 3 and 4 did not beat 12
    assert [e["lr"] for e in h] == pytest.approx([1e-3, 5e-4, 2.5e-4, 1.25e-4])
    assert load_checkpoint(out / "best.pt")["epoch"] == 2


def test_frozen_backbone_blocks_do_not_change(small_bop, tmp_path):
    out = tmp_path / "run"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out), "--epochs", "1", "--freeze", "4"]) == 0
    from poselectr.models.efficientnet import EfficientNetLite, load_lite0_weights

    ref = EfficientNetLite()
    load_lite0_weights(ref)
    trained = load_checkpoint(out / "last.pt")["model"]
    for k, v in ref.state_dict().items():
        if k.startswith(("_conv_stem", "_bn0", "_blocks.0.", "_blocks.3.")):
            assert torch.equal(trained[f"backbone.{k}"], v), k  # weights and BN statistics kept
    assert not torch.equal(trained["backbone._blocks.4._project_conv.weight"],
                           ref.state_dict()["_blocks.4._project_conv.weight"])


def test_epoch_order_shards_disjoint_halves_and_resumes_mid_epoch():
    from poselectr.train import EpochOrder

    a, b = EpochOrder(20, 3, 4, rank=0, world=2), EpochOrder(20, 3, 4, rank=1, world=2)
    oa, ob = a.order(), b.order()
    assert len(oa) == len(ob) == 10 and not set(oa) & set(ob)  # n/2 samples each, no overlap
    assert sorted([*oa, *ob]) == list(range(20))
    a.epoch = 1
    assert not np.array_equal(a.order(), oa)  # a new permutation every epoch
    a.skip_batches = 2
    assert list(a) == a.order()[8:].tolist()  # resume after 2 batches of 4
    ordered = EpochOrder(10, 3, 4, shuffle=False)
    assert list(ordered) == list(range(10))  # online sets are read in order


def _ranks_worker(rank: int, init: str, mode: str, queue) -> None:
    import torch.distributed as dist

    from poselectr.train import EpochOrder, _check_ranks

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    torch.manual_seed(0 if mode != "weights" else rank)  # "weights": as if DDP never synced them
    model = torch.nn.Linear(3, 2)
    sampler = EpochOrder(10, seed=0, batch_size=1, rank=rank if mode != "shards" else 0, world=2)
    try:
        _check_ranks(model, sampler, 2, rank)
        queue.put((rank, "ok"))
    except RuntimeError as e:
        queue.put((rank, str(e)))
    dist.destroy_process_group()


@pytest.mark.parametrize("mode", ["ok", "weights", "shards"])
def test_rank_check_catches_unsynced_weights_and_shared_shards(tmp_path, mode):
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    init = f"file://{tmp_path / 'store'}"
    mp.start_processes(_ranks_worker, args=(init, mode, queue), nprocs=2, start_method="spawn")
    answers = dict(queue.get(timeout=60) for _ in range(2))
    if mode == "ok":
        assert answers == {0: "ok", 1: "ok"}
    else:
        what = "identical weights False" if mode == "weights" else "disjoint data shards False"
        assert all(what in a for a in answers.values()), answers


def test_crop_jitter_flags_reach_the_training_crops(small_bop, tmp_path, monkeypatch):
    import poselectr.data.dataset as dataset

    made = []

    class Spy(dataset.PoseCropDataset):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(dataset, "PoseCropDataset", Spy)
    out = tmp_path / "run"
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(out), "--epochs", "1",
                 "--crop-scale-jitter", "1.2", "1.2", "--crop-shift-jitter", "0"]) == 0
    (train_set,) = [d for d in made if d.train]
    # no jitter left: a training crop is exactly the evaluation crop of the same instance
    np.testing.assert_allclose(train_set.crop_box(0, np.random.default_rng(0)), train_set.crop_box(0))
    assert load_checkpoint(out / "last.pt")["config_obj"].train.crop_scale_jitter == (1.2, 1.2)


def test_ema_run_validates_and_keeps_the_average_and_resumes_exactly(small_bop, tmp_path, capsys,
                                                                      monkeypatch):
    import poselectr.train as train_module

    validated, validate = [], train_module.validate

    def spy(model, *a, **kw):
        validated.append({k: v.clone() for k, v in model.state_dict().items()})
        return validate(model, *a, **kw)

    monkeypatch.setattr(train_module, "validate", spy)
    full, cut = tmp_path / "full", tmp_path / "cut"
    ema = ["--ema", "0.5", "--epochs", "1"]
    assert main([*TRAIN, *ema, "--data", str(small_bop), "--out", str(full)]) == 0
    last, best = load_checkpoint(full / "last.pt"), load_checkpoint(full / "best.pt")
    assert last["ema"]["updates"] == 3
    # best.pt carries the averaged weights (those validated), not the raw ones training goes on from
    assert all(torch.equal(best["model"][k], last["ema"]["model"][k]) for k in best["model"])
    assert any(not torch.equal(last["model"][k], last["ema"]["model"][k]) for k in best["model"])
    # ... and the epoch's validation figure is theirs
    assert all(torch.equal(validated[0][k], last["ema"]["model"][k]) for k in best["model"])
    # eval / export / ablate of last.pt load the average too, not the raw weights
    from_last = model_from_checkpoint(full / "last.pt")[0].state_dict()
    assert all(torch.equal(from_last[k], last["ema"]["model"][k]) for k in best["model"])
    # a kill mid-epoch resumes the average too
    assert main([*TRAIN, *ema, "--data", str(small_bop), "--out", str(cut), "--time-budget", "1e-9"]) == 0
    assert main([*TRAIN, *ema, "--data", str(small_bop), "--out", str(cut), "--resume"]) == 0
    a, b = last["ema"]["model"], load_checkpoint(cut / "last.pt")["ema"]["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _losses(_history(cut)) == _losses(last["history"])
    capsys.readouterr()
    assert main([*TRAIN, "--epochs", "2", "--data", str(small_bop), "--out", str(cut), "--resume"]) == 2
    assert "was trained with --ema 0.5; resume with it" in capsys.readouterr().err
    assert main([*TRAIN, "--ema", "0.9", "--epochs", "2", "--data", str(small_bop), "--out", str(cut),
                 "--resume"]) == 2  # another decay would not resume the same run either
    assert "was trained with --ema 0.5; resume with it" in capsys.readouterr().err
