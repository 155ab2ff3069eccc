"""The demo runs end to end on a rendered scene and refuses models it cannot show."""

import re

import pytest
import torch

from export.onnx_export import export_onnx
from poselectr.cli import main
from poselectr.config import make_config
from poselectr.models import build_model
from runtime.metadata import ModelMetadata, ObjectInfo


def _model(tmp_path, names, camera_roll=None):
    cfg = make_config("edge", num_objects=len(names))
    torch.manual_seed(0)
    objects = tuple(ObjectInfo(i + 1, n, 0.1, False, (-0.05,) * 3, (0.1,) * 3)
                    for i, n in enumerate(names))
    path = tmp_path / "m.onnx"
    export_onnx(build_model(cfg.model).eval(),
                ModelMetadata(input_size=128, objects=objects, camera_roll=camera_roll), path, dynamic_batch=True)
    return path


def test_demo_prints_poses_and_saves_a_recording(tmp_path, capsys):
    model = _model(tmp_path, ["block", "can"])
    rrd = tmp_path / "demo.rrd"
    assert main(["demo", "--model", str(model), "--frames", "3", "--rrd", str(rrd),
                 "--overlay", str(tmp_path / "strip.png")]) == 0
    out = capsys.readouterr().out
    assert out.count("frame ") == 3 and "ADD(-S) 0.1d accuracy" in out and "block:" in out
    assert rrd.stat().st_size > 10_000 and (tmp_path / "strip.png").stat().st_size > 1000


def test_demo_refuses_unknown_objects_and_missing_model(tmp_path, capsys):
    assert main(["demo", "--model", str(_model(tmp_path, ["teapot"])), "--no-rerun"]) == 2
    assert "none of the built-in synthetic objects" in capsys.readouterr().err
    assert main(["demo", "--model", str(tmp_path / "nope.onnx")]) == 2
    assert "not found" in capsys.readouterr().err


def test_demo_refuses_bad_counts_and_overlay_paths_before_it_runs(tmp_path, capsys):
    model = str(_model(tmp_path, ["block"]))
    for flags, words in [(["--frames", "0"], "--frames and --objects take counts >= 1"),
                         (["--objects", "-1"], "--frames and --objects take counts >= 1"),
                         (["--overlay", str(tmp_path)], "is a folder; give a file path"),
                         (["--overlay", str(tmp_path / "strip.xyz")], "ending in .png or .jpg"),
                         (["--overlay", str(tmp_path / "m.onnx" / "s.png")], "is a file, so no folder")]:
        assert main(["demo", "--model", model, "--no-rerun", *flags]) == 2, flags
        err = capsys.readouterr()
        assert words in err.err and "frame " not in err.out, flags
    # a missing folder is made, as for every other output
    assert main(["demo", "--model", model, "--no-rerun", "-q", "--frames", "1",
                 "--overlay", str(tmp_path / "new" / "strip.jpg")]) == 0
    assert (tmp_path / "new" / "strip.jpg").stat().st_size > 1000


def test_demo_track_scores_lost_objects_as_misses(tmp_path, capsys):
    model = _model(tmp_path, ["block", "can"])
    assert main(["demo", "--model", str(model), "--frames", "4", "--track", "--rrd",
                 str(tmp_path / "t.rrd")]) == 0
    out = capsys.readouterr().out
    assert "over 8 poses" in out  # 2 visible objects x 4 frames, lost or not
    assert re.search(r"tracking: \d of 2 tracks alive at the end", out)


def test_shipped_model_keeps_every_track_over_300_demo_frames(capsys):
    """One box per object on the first frame; the shipped int8 model's poses carry the boxes
    through the whole moving scene (docs/BENCHMARKS.md has tracked vs per-frame boxes)."""
    assert main(["demo", "--frames", "300", "--track", "--no-rerun", "-q"]) == 0
    out = capsys.readouterr().out
    assert "tracking: 3 of 3 tracks alive at the end" in out, out[-600:]
    assert "over 900 poses" in out


def test_demo_with_test_time_crops_scores_one_pose_per_object(tmp_path, capsys):
    model = str(_model(tmp_path, ["block", "can"]))
    assert main(["demo", "--model", model, "--frames", "2", "--no-rerun", "--test-time-crops", "5"]) == 0
    out = capsys.readouterr().out
    assert "over 4 poses" in out and "2 frames, 20 crops" in out  # one pose of 5 crops per object
    assert main(["demo", "--model", model, "--frames", "2", "--no-rerun", "--test-time-crops", "4"]) == 2
    assert "does not record the camera rolls it was trained on" in capsys.readouterr().err
    every_roll = str(_model(tmp_path, ["block", "can"], camera_roll=(-180.0, 180.0)))
    assert main(["demo", "--model", every_roll, "--frames", "2", "--no-rerun", "--test-time-crops", "4"]) == 0
    assert "over 4 poses" in capsys.readouterr().out  # four turned crops: one pose per object too
    with pytest.raises(SystemExit):  # a usage error, before anything runs
        main(["demo", "--model", model, "--no-rerun", "--test-time-crops", "3"])
    assert "--test-time-crops: invalid choice: 3 (choose from 1, 4, 5)" in capsys.readouterr().err
