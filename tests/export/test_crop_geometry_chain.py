"""A model trained with --crop-geometry, through export, int8, the runtime's eval and parity."""

from __future__ import annotations

import json

import pytest

from poselectr.cli import main

TRAIN = ["train", "--epochs", "1", "--batch-size", "4", "--steps-per-epoch", "3", "--workers", "0",
         "--threads", "1", "--no-progress", "--val-limit", "8", "--patience", "0"]


@pytest.fixture(scope="module")
def geometry_checkpoint(small_bop, tmp_path_factory):
    root = tmp_path_factory.mktemp("geo")
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(root / "plain")]) == 0
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(root / "geo"), "--crop-geometry",
                 "--init", str(root / "plain" / "best.pt"), "--lr", "1e-3"]) == 0
    return root / "geo" / "last.pt"


def test_export_eval_and_parity_of_a_crop_geometry_model(geometry_checkpoint, small_bop, tmp_path, capsys):
    onnx = tmp_path / "geo.onnx"
    assert main(["export", "--checkpoint", str(geometry_checkpoint), "--out", str(onnx), "--int8",
                 "--calib", str(small_bop), "--calib-split", "train", "--calib-samples", "16"]) == 0
    capsys.readouterr()
    scores = {}
    for flag, path in (("--checkpoint", geometry_checkpoint), ("--model", onnx)):
        out = tmp_path / flag.strip("-")
        assert main(["eval", flag, str(path), "--data", str(small_bop), "--split", "test", "--out", str(out)]) == 0
        scores[flag] = json.loads((out / "eval.json").read_text())
    # the runtime feeds the file each crop's geometry exactly as evaluation feeds the checkpoint
    assert scores["--model"]["mean"]["add_err_mm_median"] == pytest.approx(
        scores["--checkpoint"]["mean"]["add_err_mm_median"], abs=1e-3)
    assert main(["parity", "--checkpoint", str(geometry_checkpoint), "--onnx", str(onnx), "--int8",
                 str(onnx.with_name("geo.int8.onnx")), "--data", str(small_bop), "--split", "test",
                 "--max-drift-mm", "0.01", "--out", str(tmp_path / "parity")]) in (0, 1)
    report = json.loads((tmp_path / "parity.json").read_text())
    assert report["backends"]["onnx_fp32"]["drift"]["all"]["add_mm_mean"] < 0.01
    err, n = capsys.readouterr().err, report["n"]  # one progress bar per backend, in crops
    for name in report["backends"]:
        assert f"parity {name}: 100%" in err and f"{n}/{n}" in err, name


def test_a_calibration_set_folder_cannot_calibrate_a_crop_geometry_model(geometry_checkpoint, tmp_path, capsys):
    import numpy as np

    from export.calib_set import write_calibration_set
    from poselectr.checkpoint import model_from_checkpoint

    _, cfg, _ = model_from_checkpoint(geometry_checkpoint)
    S = cfg.model.input_size
    folder = tmp_path / "calib"
    crops = [(np.zeros((3, S, S), np.float32), 0) for _ in range(4)]
    write_calibration_set(crops, folder, input_size=S, mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225),
                          source="zeros")
    out = tmp_path / "m.onnx"
    assert main(["export", "--checkpoint", str(geometry_checkpoint), "--out", str(out), "--int8",
                 "--calib", str(folder)]) == 2
    assert "calibrate it from a BOP root" in capsys.readouterr().err
    assert not out.exists()  # refused before any file is written
    # without --int8 the folder's crops only probe the fp32 export, which needs no geometry
    assert main(["export", "--checkpoint", str(geometry_checkpoint), "--out", str(out), "--calib", str(folder)]) == 0
