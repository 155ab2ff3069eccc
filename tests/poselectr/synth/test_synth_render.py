"""The synthetic engine: what it writes is BOP, self-consistent, and what the reader reads back."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from poselectr.data.bop import BopReader
from poselectr.synth.generate import generate
from poselectr.synth.objects import builtin_object
from poselectr.synth.render import Light, Placement, Renderer
from poselectr.synth.scenes import random_rotation
from runtime.geometry import project_points


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_is_bop(tiny_root: Path) -> None:
    assert (tiny_root / "models" / "models_info.json").is_file()
    assert (tiny_root / "models" / "obj_000001.ply").is_file()
    assert (tiny_root / "camera.json").is_file()
    for split, scenes, images in (("train", 2, 3), ("test", 1, 2)):
        sdirs = sorted((tiny_root / split).iterdir())
        assert [d.name for d in sdirs] == [f"{i:06d}" for i in range(scenes)]
        for sdir in sdirs:
            gt = json.loads((sdir / "scene_gt.json").read_text())
            info = json.loads((sdir / "scene_gt_info.json").read_text())
            cam = json.loads((sdir / "scene_camera.json").read_text())
            assert list(gt) == list(info) == list(cam) == [str(i) for i in range(images)]
            for im, records in gt.items():
                assert (sdir / "rgb" / f"{int(im):06d}.png").is_file()
                assert len(records) == len(info[im]) == 2
                for k, r in enumerate(records):
                    assert set(r) == {"cam_R_m2c", "cam_t_m2c", "obj_id"}
                    assert len(r["cam_R_m2c"]) == 9 and len(r["cam_t_m2c"]) == 3
                    assert 350 - 1e-6 <= r["cam_t_m2c"][2] <= 900 + 1e-6  # mm
                    assert (sdir / "mask_visib" / f"{int(im):06d}_{k:06d}.png").is_file()
                    assert set(info[im][k]) >= {"bbox_obj", "bbox_visib", "px_count_all", "px_count_visib",
                                                "visib_fract"}
                assert len(cam[im]["cam_K"]) == 9 and "depth_scale" in cam[im]
    targets = json.loads((tiny_root / "test_targets_bop19.json").read_text())
    assert targets and set(targets[0]) == {"scene_id", "im_id", "obj_id", "inst_count"}


def test_models_info_marks_symmetry_in_mm(tiny_root: Path, tiny_models) -> None:
    info = json.loads((tiny_root / "models" / "models_info.json").read_text())
    can, block = info["1"], info["2"]
    assert can["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    assert "symmetries_continuous" not in block and "symmetries_discrete" not in block
    # mm in the file: the can is 70 x 70 x 120 mm, the block 100 x 70 x 50 mm.
    assert can["size_x"] == pytest.approx(70.0, abs=1e-3) and can["size_z"] == pytest.approx(120.0, abs=1e-3)
    assert block["diameter"] == pytest.approx(np.sqrt(100**2 + 70**2 + 50**2), abs=1e-3)
    reader = BopReader(tiny_root)
    assert reader.objects[1].symmetric and not reader.objects[2].symmetric
    assert reader.objects[2].diameter == pytest.approx(block["diameter"] / 1000.0)
    assert reader.objects[1].name == "can"


def test_reader_round_trip_and_boxes_match_projection(tiny_root: Path) -> None:
    reader = BopReader(tiny_root)
    instances = reader.instances("train", min_visib=0.0)
    assert len(instances) == 12  # 6 images x 2 objects, none lost
    gaps = []
    for inst in instances:
        assert np.allclose(inst.R @ inst.R.T, np.eye(3), atol=1e-9) and np.linalg.det(inst.R) > 0
        assert 0.35 - 1e-9 <= inst.t[2] <= 0.9 + 1e-9  # metres after reading
        if inst.bbox_obj[2] < 0:
            continue  # fully hidden: BOP gives no box
        uv = project_points(reader.model_vertices(inst.obj_id), inst.R, inst.t, inst.K)
        x, y, w, h = inst.bbox_obj
        # Pixels are covered when their centre (integer coordinates) is inside the projection,
        # so the mask box lies inside the projected extent, by under a pixel per side; a corner
        # sharper than 90 deg can cover no pixel centre in its last pixel, hence the 1.5 bound.
        gap = np.array([x - uv[:, 0].min(), y - uv[:, 1].min(), uv[:, 0].max() - (x + w), uv[:, 1].max() - (y + h)])
        assert np.all(gap > -1e-3), (inst, gap)
        assert np.all(gap < 1.5), (inst, gap)
        gaps.append(gap)
    gaps = np.array(gaps)
    # No systematic offset: a half-pixel error in the camera model would move the mean to 0 or 1.
    assert 0.3 < gaps.mean() < 0.7, gaps.mean()
    assert np.mean(gaps < 1.0) > 0.9


def test_masks_agree_with_gt_info(tiny_root: Path) -> None:
    reader = BopReader(tiny_root)
    for split in ("train", "test"):
        for inst in reader.instances(split, min_visib=0.0):
            mask = cv2.imread(str(inst.mask_path), cv2.IMREAD_UNCHANGED)
            assert mask.shape == (120, 160) and set(np.unique(mask)) <= {0, 255}
            sdir = inst.rgb_path.parent.parent
            info = json.loads((sdir / "scene_gt_info.json").read_text())[str(inst.im_id)][inst.gt_index]
            ys, xs = np.nonzero(mask)
            assert info["px_count_visib"] == len(xs)
            assert info["px_count_visib"] <= info["px_count_valid"] <= info["px_count_all"]
            assert info["visib_fract"] == pytest.approx(len(xs) / info["px_count_all"])
            if len(xs):
                assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()]
                bx, by, bw, bh = info["bbox_obj"]
                vx, vy, vw, vh = info["bbox_visib"]
                assert bx <= vx and by <= vy and vx + vw <= bx + bw and vy + vh <= by + bh
    # Masks of one image never overlap (each pixel shows one surface).
    sdir = tiny_root / "train" / "000000"
    m0 = cv2.imread(str(sdir / "mask_visib" / "000000_000000.png"), 0) > 0
    m1 = cv2.imread(str(sdir / "mask_visib" / "000000_000001.png"), 0) > 0
    assert not np.any(m0 & m1)


def test_id_buffer_matches_colour_render() -> None:
    """Object ids mark exactly the pixels where the object's colour replaced the background."""
    block = builtin_object("block")
    r = Renderer([block], 160, 120)
    K = np.array([[143.0, 0, 80.0], [0, 143.0, 60.0], [0, 0, 1]])
    bg = np.zeros((120, 160, 3), np.uint8)
    bg[:] = (255, 0, 255)
    rng = np.random.default_rng(3)
    out = r.render(K, [Placement(0, random_rotation(rng), np.array([0.02, -0.01, 0.5]))], bg, Light(), [1], True)
    inside = out.ids == 1
    assert 500 < inside.sum() < 120 * 160
    assert np.all(out.rgb[~inside] == (255, 0, 255))
    assert np.all(np.any(out.rgb[inside] != (255, 0, 255), axis=1))
    # Depth is metric: the block's centre is 0.5 m away and it is 13 cm across.
    assert np.all(out.depth[~inside] == 0)
    assert 0.5 - 0.07 < out.depth[inside].min() < out.depth[inside].max() < 0.5 + 0.07
    r.release()


def test_truncated_object_counts_pixels_outside_the_frame() -> None:
    """bbox_obj and px_count_all include the part of the silhouette cut off by the border."""
    from poselectr.synth.bop_writer import gt_info_entry

    can = builtin_object("can")
    r = Renderer([can], 160, 120)
    K = np.array([[143.0, 0, 80.0], [0, 143.0, 60.0], [0, 0, 1]])
    p = Placement(0, np.eye(3), np.array([-0.30, 0.0, 0.6]))  # centre projects 70 px left of u=80
    out = r.render(K, [p], np.zeros((120, 160, 3), np.uint8), Light(), [1])
    full, offset = r.full_mask(K, p)
    info = gt_info_entry(full, offset, out.ids == 1, 160, 120)
    assert info["bbox_obj"][0] < 0 and info["bbox_visib"][0] == 0
    assert info["px_count_valid"] == info["px_count_visib"] < info["px_count_all"]
    assert 0.2 < info["visib_fract"] < 0.8
    r.release()


def test_same_seed_identical_files_any_worker_count(
    tmp_path: Path, tiny_root: Path, tiny_models, make_tiny_config
) -> None:
    other = tmp_path / "again"
    generate(other, tiny_models, make_tiny_config(), workers=2, progress=False)
    assert _files(other) == _files(tiny_root)
    changed = tmp_path / "seed8"
    generate(changed, tiny_models, make_tiny_config(seed=8), workers=1, progress=False)
    a, b = _files(changed), _files(tiny_root)
    assert a["models/models_info.json"] == b["models/models_info.json"]
    assert a["train/000000/rgb/000000.png"] != b["train/000000/rgb/000000.png"]


def test_test_split_is_a_different_stream(tiny_root: Path) -> None:
    train = (tiny_root / "train/000000/rgb/000000.png").read_bytes()
    test = (tiny_root / "test/000000/rgb/000000.png").read_bytes()
    assert train != test
    gt_train = json.loads((tiny_root / "train/000000/scene_gt.json").read_text())["0"]
    gt_test = json.loads((tiny_root / "test/000000/scene_gt.json").read_text())["0"]
    assert gt_train != gt_test


def test_cli_refuses_to_overwrite_and_writes_contact_sheet(tmp_path: Path) -> None:
    from poselectr.cli import main

    out = tmp_path / "cli"
    sheet = tmp_path / "sheet.png"
    args = ["synth", "--preset", "tiny", "--out", str(out), "--builtin", "cone,mug", "--train-images", "4",
            "--test-images", "0", "--workers", "1", "--no-progress", "--contact-sheet", str(sheet)]
    assert main(args) == 0
    img = cv2.imread(str(sheet))
    assert img is not None and img.shape[1] > 320
    assert BopReader(out).obj_ids == [1, 2] and not (out / "test").exists()
    assert main(args) == 2  # refuses to mix datasets without --overwrite
    assert main(args + ["--overwrite"]) == 0


def test_user_models_and_unit_check(tmp_path: Path) -> None:
    import trimesh

    from poselectr.cli import main
    from poselectr.synth.objects import load_user_meshes
    from runtime.errors import PoselectrError

    mdir = tmp_path / "meshes"
    mdir.mkdir()
    trimesh.creation.box(extents=(80.0, 60.0, 40.0)).export(mdir / "a_box.obj")  # millimetres
    out = tmp_path / "user"
    assert main(["synth", "--preset", "tiny", "--out", str(out), "--models", str(mdir), "--train-images", "2",
                 "--test-images", "0", "--workers", "1", "--no-progress"]) == 0
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert list(info) == ["1"] and info["1"]["size_x"] == pytest.approx(80.0, abs=1e-3)
    with pytest.raises(PoselectrError, match="--models-unit mm"):
        load_user_meshes(mdir, unit="m")  # 80 m across: the message suggests the fix


def test_synth_cli_parses_without_heavy_imports() -> None:
    code = (
        "import argparse, sys; import poselectr.commands.synth as m; p = argparse.ArgumentParser(); "
        "m.add_arguments(p); p.parse_args(['--preset', 'benchmark']); "
        "print(sorted(x for x in ('torch', 'moderngl', 'trimesh') if x in sys.modules))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[3])
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
