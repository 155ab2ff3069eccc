"""A checkpoint with a fitted depth correction: `fit-depth`, eval, export, the runtime's eval, parity."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from poselectr.cli import main

ASSETS = Path(__file__).resolve().parents[2] / "poselectr" / "assets"

TRAIN = ["train", "--epochs", "1", "--batch-size", "4", "--steps-per-epoch", "3", "--workers", "0",
         "--threads", "1", "--no-progress", "--val-limit", "8", "--patience", "0"]
# an untrained model's depth is far off: fit on every crop, and on the few small_bop has
LOOSE = ["--max-log-error", "5", "--min-crops", "2"]


@pytest.fixture(scope="module")
def checkpoints(small_bop, tmp_path_factory):
    # an untrained model's poses are too far off for any box side to agree with them: every side
    # is used here, in every decoder of this module, so the box refinement is fitted and carried
    patch = pytest.MonkeyPatch()
    patch.setattr("runtime.box_fit.AGREEMENT", 1e6)
    root = tmp_path_factory.mktemp("depthfit")
    assert main([*TRAIN, "--data", str(small_bop), "--out", str(root / "run")]) == 0
    raw, fitted = root / "run" / "best.pt", root / "fitted.pt"
    assert main(["fit-depth", "--checkpoint", str(raw), "--data", str(small_bop), "--split", "train",
                 "--out", str(fitted), *LOOSE]) == 0
    yield raw, fitted
    patch.undo()


def _eval(flag, path, data, out):
    assert main(["eval", flag, str(path), "--data", str(data), "--split", "test", "--out", str(out)]) == 0
    return json.loads((out / "eval.json").read_text())


def test_the_fitted_checkpoint_carries_the_correction_and_eval_applies_it(checkpoints, small_bop, tmp_path, capsys):
    from poselectr.checkpoint import load_checkpoint
    from poselectr.evaluate import objects_from_checkpoint

    raw, fitted = checkpoints
    objects = objects_from_checkpoint(load_checkpoint(fitted))
    assert all(len(o.depth_correction) == 2 for o in objects)
    # the box refinement too, with the outlines of the root's meshes it needs
    assert all(len(o.box_fit) == 2 and o.box_fit[0] == 0.25 and o.outline for o in objects)
    assert all(o.depth_correction == () and o.box_fit == () for o in objects_from_checkpoint(load_checkpoint(raw)))
    a = _eval("--checkpoint", raw, small_bop, tmp_path / "raw")
    b = _eval("--checkpoint", fitted, small_bop, tmp_path / "fit")
    # the same rotations, other depths
    assert a["mean"]["rot_err_deg_median"] == pytest.approx(b["mean"]["rot_err_deg_median"], abs=1e-9)
    assert a["mean"]["trans_err_mm_median"] != pytest.approx(b["mean"]["trans_err_mm_median"], abs=1e-3)
    # refitting a fitted checkpoint starts from the model's own depth: the same coefficients
    again = tmp_path / "again.pt"
    assert main(["fit-depth", "--checkpoint", str(fitted), "--data", str(small_bop), "--out", str(again), *LOOSE]) == 0
    assert objects_from_checkpoint(load_checkpoint(again)) == objects
    assert "held out (fitted on even image ids" in capsys.readouterr().out
    # the paint check needs an asymmetric solid of revolution: none among block, can, ell
    painted = tmp_path / "painted.pt"
    assert main(["fit-depth", "--checkpoint", str(fitted), "--data", str(small_bop), "--out", str(painted),
                 "--paint-check", *LOOSE]) == 0
    assert "no object for the paint check" in capsys.readouterr().out
    assert objects_from_checkpoint(load_checkpoint(painted)) == objects
    # a last.pt is the training state `train --resume` reads: not overwritten by the fit
    last = raw.with_name("last.pt")
    assert main(["fit-depth", "--checkpoint", str(last), "--data", str(small_bop), "--out", str(last)]) == 2
    assert "train --resume" in capsys.readouterr().err
    bad = tmp_path / "x.onnx"
    assert main(["fit-depth", "--checkpoint", str(raw), "--data", str(small_bop), "--out", str(bad)]) == 2
    assert "--out" in capsys.readouterr().err


def test_the_exported_files_decode_with_the_correction_and_parity_refuses_a_stale_one(checkpoints, small_bop,
                                                                                     tmp_path, capsys):
    from runtime.session import PoseSession

    raw, fitted = checkpoints
    onnx = tmp_path / "fitted.onnx"
    assert main(["export", "--checkpoint", str(fitted), "--out", str(onnx), "--int8", "--calib", str(small_bop),
                 "--calib-split", "train", "--calib-samples", "16"]) == 0
    from poselectr.checkpoint import load_checkpoint
    from poselectr.evaluate import objects_from_checkpoint

    want = [o.depth_correction for o in objects_from_checkpoint(load_checkpoint(fitted))]
    boxes = [(o.box_fit, o.outline) for o in objects_from_checkpoint(load_checkpoint(fitted))]
    assert load_checkpoint(fitted)["camera_roll"] == [-180.0, 180.0]  # trained on uniform views, kept by the fit
    for f in (onnx, onnx.with_name("fitted.int8.onnx")):
        assert PoseSession(f).metadata.camera_roll == (-180.0, 180.0)  # carried into both files
        assert [o.depth_correction for o in PoseSession(f).metadata.objects] == want
        assert [(o.box_fit, o.outline) for o in PoseSession(f).metadata.objects] == boxes
    pt = _eval("--checkpoint", fitted, small_bop, tmp_path / "pt")
    deployed = _eval("--model", onnx, small_bop, tmp_path / "onnx")
    assert deployed["mean"]["trans_err_mm_median"] == pytest.approx(pt["mean"]["trans_err_mm_median"], abs=1e-3)
    capsys.readouterr()
    # a file exported before the fit decodes other depths than the checkpoint: refused, not scored
    old = tmp_path / "raw.onnx"
    assert main(["export", "--checkpoint", str(raw), "--out", str(old)]) == 0
    capsys.readouterr()
    parity = ["parity", "--checkpoint", str(fitted), "--onnx", str(old), "--data", str(small_bop),
              "--split", "test", "--max-drift-mm", "0.01", "--out", str(tmp_path / "parity")]
    assert main(parity) == 2 and "another depth correction" in capsys.readouterr().err
    # so do the emulated-target comparison (before any emulator starts) and bench's given files
    assert main(["parity", "--target", "aarch64", "--onnx", str(onnx), "--int8", str(old), "--data",
                 str(small_bop), "--split", "test", "--out", str(tmp_path / "target")]) == 2
    assert "another depth correction" in capsys.readouterr().err
    assert main(["bench", "--checkpoint", str(fitted), "--onnx", str(old), "--int8", str(old), "--out",
                 str(tmp_path / "bench")]) == 2
    assert "another depth correction" in capsys.readouterr().err
    # --update-model writes the fit into that file's metadata; its graph stays as it was. The file
    # is made as one exported before `crop_geometry` was a config field (the shipped edge file)
    import onnx

    from runtime.model_file import set_metadata, write_model

    proto, meta = onnx.load(str(old)), PoseSession(old).metadata
    older = {k: v for k, v in meta.model_config.items() if k != "crop_geometry"}
    set_metadata(proto, replace(meta, model_config=older))
    write_model(proto, old)
    graph = onnx_graph(old)
    assert main(["fit-depth", "--checkpoint", str(raw), "--data", str(small_bop), "--out", str(tmp_path / "f.pt"),
                 "--update-model", str(old), *LOOSE]) == 0
    assert [o.depth_correction for o in PoseSession(old).metadata.objects] == want
    assert [(o.box_fit, o.outline) for o in PoseSession(old).metadata.objects] == boxes
    assert onnx_graph(old) == graph
    assert main(parity) == 0
    # a file of another model is refused before anything is fitted
    capsys.readouterr()
    assert main(["fit-depth", "--checkpoint", str(raw), "--data", str(small_bop), "--out", str(tmp_path / "g.pt"),
                 "--update-model", str(ASSETS / "edge.int8.onnx")]) == 2
    assert "was not exported from" in capsys.readouterr().err and not (tmp_path / "g.pt").exists()


def onnx_graph(path) -> bytes:
    import onnx

    return onnx.load(str(path)).graph.SerializeToString()
