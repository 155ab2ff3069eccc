"""BOP models in, BOP ids out; the LM-O scene distribution (upright views, photos, camera effects)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from poselectr.data.bop import BopReader
from poselectr.synth.bop_writer import write_bop_json, write_ply
from poselectr.synth.objects import builtin_object, load_bop_models
from poselectr.synth.scenes import (
    SceneParams,
    photo_background,
    ray_rotation,
    scene_background,
    sensor_effects,
    upright_rotation,
)
from runtime.errors import PoselectrError

# A discrete 180 deg turn about z, as BOP writes it (row-major 4x4, translation in mm).
FLIP_Z = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]


def _bop_models(folder: Path) -> Path:
    """A BOP models folder with objects 5 (block, no symmetry) and 11 (ell, one discrete)."""
    folder.mkdir(parents=True)
    info = {}
    for obj_id, name in ((5, "block"), (11, "ell")):
        m = builtin_object(name, max_edge=0.02)
        write_ply(folder / f"obj_{obj_id:06d}.ply", m)
        info[obj_id] = m.models_info()
    info[11]["symmetries_discrete"] = [FLIP_Z]
    write_bop_json(folder / "models_info.json", info)
    return folder


def test_bop_models_keep_their_ids_and_symmetries_through_synth(tmp_path: Path) -> None:
    from poselectr.cli import main

    models = _bop_models(tmp_path / "models")
    out = tmp_path / "renders"
    assert main(["synth", "--preset", "tiny", "--out", str(out), "--models", str(models), "--names",
                 "box,ell", "--train-images", "3", "--test-images", "2", "--workers", "1",
                 "--no-progress"]) == 0
    reader = BopReader(out)
    assert reader.obj_ids == [5, 11]
    assert [reader.objects[i].name for i in (5, 11)] == ["box", "ell"]
    assert not reader.objects[5].symmetric
    (sym,) = reader.objects[11].symmetries_discrete
    assert np.allclose(sym, np.array(FLIP_Z, dtype=float).reshape(4, 4))
    seen = {i.obj_id for split in ("train", "test") for i in reader.instances(split, min_visib=0.0)}
    assert seen == {5, 11}
    targets = json.loads((out / "test_targets_bop19.json").read_text())
    assert {t["obj_id"] for t in targets} <= {5, 11}


def test_bop_models_folder_must_agree_with_its_info(tmp_path: Path) -> None:
    models = _bop_models(tmp_path / "models")
    (models / "obj_000011.ply").unlink()
    with pytest.raises(PoselectrError, match=r"meshes \[5\] and models_info.json ids \[5, 11\]"):
        load_bop_models(models)


def _camera_elevation(R: np.ndarray, t: np.ndarray) -> float:
    """Elevation [deg] of the camera above the model's x-y plane, seen from the model."""
    to_cam = -R.T @ t
    return float(np.degrees(np.arcsin(to_cam[2] / np.linalg.norm(to_cam))))


def test_upright_views_stay_in_the_elevation_range_with_z_up_in_the_image() -> None:
    params = SceneParams(view="upright", elevation_range=(10.0, 60.0), roll_range=(0.0, 0.0))
    rng = np.random.default_rng(0)
    for _ in range(200):
        t = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(0.4, 1.2)])
        R = upright_rotation(rng, t, params)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert 10.0 - 1e-6 <= _camera_elevation(R, t) <= 60.0 + 1e-6
        # In the allocentric frame (object on the optical axis) the model's +z points up the
        # image (negative camera y) and has no sideways part when the camera does not roll.
        z_img = (ray_rotation(t).T @ R) @ np.array([0.0, 0.0, 1.0])
        assert z_img[1] < 0 and abs(z_img[0]) < 1e-9


def test_ray_rotation_takes_the_optical_axis_to_the_ray() -> None:
    t = np.array([0.2, -0.1, 0.7])
    assert np.allclose(ray_rotation(t) @ [0, 0, 1], t / np.linalg.norm(t))
    assert np.allclose(ray_rotation(np.array([0, 0, 2.0])), np.eye(3))


def test_photo_backgrounds_and_camera_effects_change_the_frame_deterministically() -> None:
    photo = photo_background(np.random.default_rng(3), 320, 240)
    assert photo.shape == (240, 320, 3) and photo.dtype == np.uint8 and photo.std() > 5
    assert np.array_equal(photo, photo_background(np.random.default_rng(3), 320, 240))
    always = SceneParams(photo_backgrounds=1.0)
    rng = np.random.default_rng(3)
    rng.random()  # the draw that picks photo or procedural
    assert np.array_equal(scene_background(np.random.default_rng(3), 320, 240, always),
                          photo_background(rng, 320, 240))
    never = scene_background(np.random.default_rng(3), 320, 240, SceneParams())
    assert not np.array_equal(never, photo)
    frame = np.full((48, 64, 3), 128, np.uint8)
    a, b = (sensor_effects(frame, np.random.default_rng(s)) for s in (1, 1))
    assert np.array_equal(a, b) and a.shape == frame.shape and a.dtype == np.uint8
    assert not np.array_equal(a, frame)


def test_default_scenes_draw_exactly_what_they_drew_before_the_new_options() -> None:
    """A dataset made before upright views, highlights and photos renders the same today."""
    from poselectr.synth.scenes import random_rotation, sample_light, sample_scene

    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    spec = sample_scene(np.random.default_rng(5), [0], [0.1], K, 320, 240, SceneParams(), 0, 1)
    rng = np.random.default_rng(5)
    rng.uniform(), rng.uniform(), rng.uniform()  # z, u, v: the first object's first try is taken
    R = random_rotation(rng)
    light = sample_light(rng)
    assert np.allclose(spec.objects[0].R, R)
    assert spec.light == light and light.specular == 0.0


def test_bop_ids_survive_train_export_and_the_runtime(tmp_path: Path) -> None:
    """Renders of a BOP models folder -> checkpoint -> ONNX -> runtime: the ids stay BOP's."""
    from poselectr.checkpoint import load_checkpoint
    from poselectr.cli import main
    from runtime.session import PoseSession

    models = _bop_models(tmp_path / "models")
    data = tmp_path / "renders"
    assert main(["synth", "--preset", "tiny", "--out", str(data), "--models", str(models), "--names",
                 "box,ell", "--train-images", "8", "--test-images", "2", "--images-per-scene", "4",
                 "--workers", "1", "--no-progress"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--data", str(data), "--preset", "edge", "--backbone-weights", "none",
                 "--epochs", "1", "--batch-size", "4", "--steps-per-epoch", "2", "--workers", "0",
                 "--threads", "1", "--no-progress", "--val-limit", "4", "--out", str(run)]) == 0
    ck = load_checkpoint(run / "last.pt")
    assert [(o["obj_id"], o["name"], o["symmetric"]) for o in ck["objects"]] == [(5, "box", False), (11, "ell", True)]
    onnx = tmp_path / "m.onnx"
    assert main(["export", "--checkpoint", str(run / "last.pt"), "--out", str(onnx)]) == 0
    meta = PoseSession(onnx, threads=1).metadata
    assert [(o.obj_id, o.name, o.symmetric) for o in meta.objects] == [(5, "box", False), (11, "ell", True)]
    frames = data / "test" / "000000" / "rgb"
    out = tmp_path / "poses.jsonl"
    assert main(["run", "--model", str(onnx), "--source", str(frames), "--intrinsics", str(data / "camera.json"),
                 "--box", "11,40,30,60,50", "--no-track", "--json-out", str(out), "-q"]) == 0
    first = json.loads(out.read_text().splitlines()[0])
    assert [(p["obj_id"], p["name"]) for p in first["poses"]] == [(11, "ell")]
