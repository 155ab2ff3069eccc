"""`poselectr train` on damaged datasets: what makes the data unusable is one `error:` line naming
the file and the fix, before training starts; single bad images are skipped and counted."""

from __future__ import annotations

import json
import logging
import shutil

import pytest

from poselectr.cli import main

FAST = ["train", "--batch-size", "4", "--steps-per-epoch", "2", "--epochs", "1", "--workers", "0",
        "--threads", "1", "--val-limit", "4", "--no-progress", "--checkpoint-every", "0"]


@pytest.fixture
def data(small_bop, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(small_bop, root)
    return root


def _train(capsys, data, out, *extra):
    rc = main([*FAST, "--data", str(data), "--out", str(out), *extra])
    return rc, capsys.readouterr().err.strip().splitlines()


def _edit_json(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


SCENE = "train/000000"
CASES = {
    # name: (damage(root), phrases of the one error line)
    "no models_info.json": (lambda r: (r / "models/models_info.json").unlink(),
                            ["models_info.json", "check the dataset root"]),
    "models_info.json not JSON": (lambda r: (r / "models/models_info.json").write_text("{"),
                                  ["models_info.json is not valid JSON", "re-extract or regenerate"]),
    "object without diameter": (
        lambda r: _edit_json(r / "models/models_info.json", lambda d: d["1"].pop("diameter")),
        ["object 1 lacks or has a bad 'diameter'", "calc_model_info.py"]),
    "no scene_gt.json": (lambda r: (r / SCENE / "scene_gt.json").unlink(),
                         ["scene_gt.json", "ground-truth poses"]),
    "scene_gt_info.json disagrees": (
        lambda r: _edit_json(r / SCENE / "scene_gt_info.json", lambda d: d["0"].pop()),
        ["the files disagree", "regenerate scene_gt_info.json"]),
    "no scene_camera.json": (lambda r: (r / SCENE / "scene_camera.json").unlink(),
                             ["scene_camera.json", "camera matrices"]),
    "camera missing for an image": (
        lambda r: _edit_json(r / SCENE / "scene_camera.json", lambda d: d.pop("3")),
        ["has no camera for image 3", "regenerate the scene"]),
    "an object the models do not know": (
        lambda r: _edit_json(r / SCENE / "scene_gt.json", lambda d: d["0"][0].update(obj_id=99)),
        ["has object 99", "use the models of the same dataset"]),
    "a malformed pose": (
        lambda r: _edit_json(r / SCENE / "scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[1, 2])),
        ["instance 0 is malformed", "BOP records need"]),
    "no rgb folder": (lambda r: shutil.rmtree(r / SCENE / "rgb"), ["rgb is missing or empty"]),
    "a PLY model missing": (lambda r: (r / "models/obj_000002.ply").unlink(),
                            ["missing model", "obj_000002.ply"]),
    "a PLY model that is garbage": (lambda r: (r / "models/obj_000002.ply").write_bytes(b"ply\nnonsense"),
                                    ["obj_000002.ply", "re-extract the dataset's models"]),
    "no such dataset": (lambda r: shutil.rmtree(r), ["does not exist", "models/ and the splits"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_unusable_dataset_is_one_line_before_training(data, tmp_path, capsys, case):
    damage, phrases = CASES[case]
    damage(data)
    rc, err = _train(capsys, data, tmp_path / "out")
    assert rc == 2, err
    errors = [line for line in err if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in "\n".join(err), err
    for p in phrases:
        assert p in errors[0], (p, errors[0])
    assert not (tmp_path / "out" / "last.pt").exists()


def test_missing_and_damaged_images_are_skipped_and_counted(data, tmp_path, capsys, caplog):
    rgb = data / SCENE / "rgb"
    (rgb / "000001.png").unlink()
    (rgb / "000002.png").unlink()
    png = (rgb / "000004.png").read_bytes()
    (rgb / "000004.png").write_bytes(png[: len(png) // 3])  # truncated: found only when read
    with caplog.at_level(logging.WARNING):
        rc, err = _train(capsys, data, tmp_path / "out", "--steps-per-epoch", "9")
    assert rc == 0, err
    text = caplog.text
    assert "image file missing" in text and "skipped" in text  # counted when indexing
    assert "cannot decode" in text and "000004.png" in text and "skipped; 1 so far" in text
    assert (tmp_path / "out" / "last.pt").exists()


def test_all_images_damaged_is_one_line_also_from_a_worker_process(data, tmp_path, capsys):
    """In a DataLoader worker the error comes back wrapped in the worker's traceback; the CLI
    still prints the one line."""
    for p in (data / "train").glob("*/rgb/*.png"):
        p.write_bytes(p.read_bytes()[:100])
    rc, err = _train(capsys, data, tmp_path / "out", "--workers", "1")
    errors = [line for line in err if line.startswith("error: ")]
    assert rc == 2 and len(errors) == 1, err
    assert "images in a row cannot be decoded" in errors[0] and "regenerate or re-extract" in errors[0]
    assert not any("Traceback" in line or line.startswith("  File") for line in err), err
