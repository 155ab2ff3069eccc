"""The synthetic data engine: random scenes rendered with OpenGL, written as a BOP dataset.

Each image is drawn from its own generator seeded by (seed, split, scene, image), so the output
is byte-identical for a seed whatever the number of workers, and the test split's stream is
disjoint from the training one (held-out scenes). Workers are spawned processes, each with its
own EGL context; they render and write the image files, and the parent writes each scene's JSON
files as soon as the scene is complete (an interrupted run leaves complete scenes readable).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from poselectr.synth import bop_writer
from poselectr.synth.objects import ObjectModel, object_ids, occluder_shapes
from poselectr.synth.scenes import SceneParams, image_rng, sample_scene, scene_background, sensor_effects
from runtime.errors import PoselectrError

# LINEMOD's camera (BOP's lm/camera.json), at 640x480.
LINEMOD_K = ((572.4114, 0.0, 325.2611), (0.0, 573.57043, 242.04899), (0.0, 0.0, 1.0))
DEPTH_SCALE = 0.1  # depth PNG unit [mm], as BOP's PBR renders
TASK_IMAGES = 16  # images per worker task: large enough to amortize IPC, small for a smooth bar
OUTPUT_NAMES = ("models", "camera.json", "synth_info.json", "test_targets_bop19.json")


@dataclass(frozen=True)
class SplitSpec:
    """One split to render.

    Attributes:
        name: BOP split folder ("train", "test").
        images: number of images.
        objects_per_image: annotated objects per image (capped at the number of objects).
    """

    name: str
    images: int
    objects_per_image: int = 1


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines the rendered files (the output is a function of this).

    Attributes:
        width, height: image size [px].
        K: (3, 3) camera matrix [px], as nested tuples.
        splits: the splits to render.
        images_per_scene: images per BOP scene folder.
        seed: base seed.
        scene: the scene distribution (depths [m], occluders, ...).
        png_level: PNG compression level 0-9 of the written images and masks.
        image_format: "png" or "jpg" for rgb/.
        with_depth: also write depth/ PNGs.
        occluders: whether occluder shapes are available at all.
    """

    width: int = 640
    height: int = 480
    K: tuple[tuple[float, float, float], ...] = LINEMOD_K
    splits: tuple[SplitSpec, ...] = (SplitSpec("train", 1000, 3), SplitSpec("test", 100, 3))
    images_per_scene: int = 500
    seed: int = 0
    scene: SceneParams = field(default_factory=SceneParams)
    png_level: int = 1
    image_format: str = "png"
    with_depth: bool = False
    occluders: bool = True

    def check(self) -> None:
        if self.width < 16 or self.height < 16:
            raise PoselectrError(f"image size {self.width}x{self.height} is too small; use at least 16x16")
        if self.images_per_scene < 1:
            raise PoselectrError("--images-per-scene must be at least 1")
        if not 0 <= self.png_level <= 9:
            raise PoselectrError(f"--png-compression must be 0-9, got {self.png_level}")
        if self.image_format not in ("png", "jpg"):
            raise PoselectrError(f"--image-format must be png or jpg, got {self.image_format!r}")
        lo, hi = self.scene.depth_range
        if not 0.05 < lo <= hi:
            raise PoselectrError(f"depth range {lo}-{hi} m is invalid; use e.g. --depth-min 0.35 --depth-max 0.9")
        for s in self.splits:
            if s.images < 0 or s.objects_per_image < 1:
                raise PoselectrError(f"split {s.name}: need images >= 0 and objects per image >= 1")
            if s.objects_per_image > 254:
                raise PoselectrError("at most 254 objects per image (the id buffer is 8-bit)")

    def camera(self) -> np.ndarray:
        return np.array(self.K, dtype=np.float64)


def scaled_linemod_k(width: int, height: int) -> tuple[tuple[float, float, float], ...]:
    """LINEMOD's K scaled to another image size (same field of view)."""
    sx, sy = width / 640.0, height / 480.0
    (fx, _, cx), (_, fy, cy), _ = LINEMOD_K
    return ((fx * sx, 0.0, cx * sx), (0.0, fy * sy, cy * sy), (0.0, 0.0, 1.0))


@dataclass
class SynthReport:
    """What a run produced and how fast.

    Attributes:
        root: dataset root.
        images: rendered images per split.
        instances: annotated instances per split.
        seconds: wall time of the rendering [s] (model writing excluded).
        bytes: size of the rendered split folders [B].
    """

    root: Path
    images: dict[str, int]
    instances: dict[str, int]
    seconds: float
    bytes: int

    @property
    def images_per_second(self) -> float:
        return sum(self.images.values()) / max(self.seconds, 1e-9)

    @property
    def mb_per_1000_images(self) -> float:
        n = sum(self.images.values())
        return self.bytes / 1e6 / max(n, 1) * 1000


# --------------------------------------------------------------------------- one image (worker)


class _Worker:
    """Per-process state: the renderer and what every image needs."""

    def __init__(self, models: list[ObjectModel], diameters: list[float], cfg: SynthConfig, root: str) -> None:
        from poselectr.synth.render import Renderer

        self.cfg = cfg
        self.root = Path(root)
        self.n_objects = len(models)
        self.obj_ids = object_ids(models)
        self.occluders = occluder_shapes() if cfg.occluders else []
        self.diameters = list(diameters) + [1.0] * len(self.occluders)
        self.renderer = Renderer(models + self.occluders, cfg.width, cfg.height)
        self.K = cfg.camera()

    def image(self, split: SplitSpec, scene_id: int, im_id: int) -> tuple[list[dict], list[dict]]:
        """Render and write one image; returns its scene_gt and scene_gt_info records."""
        cfg, W, H = self.cfg, self.cfg.width, self.cfg.height
        rng = image_rng(cfg.seed, split.name, scene_id, im_id)
        k = min(split.objects_per_image, self.n_objects)
        chosen = [int(i) for i in rng.choice(self.n_objects, size=k, replace=False)]
        spec = sample_scene(
            rng, chosen, self.diameters, self.K, W, H, cfg.scene, len(self.occluders), self.n_objects
        )
        background = scene_background(rng, W, H, cfg.scene)
        out = self.renderer.render(self.K, spec.placements, background, spec.light, spec.ids, cfg.with_depth)
        rgb = sensor_effects(out.rgb, rng) if cfg.scene.sensor else out.rgb
        boxes = [self.renderer.projected_bbox(self.K, p) for p in spec.placements]
        sdir = bop_writer.scene_dir(self.root, split.name, scene_id)
        gts, infos = [], []
        for gt_idx, p in enumerate(spec.objects):
            visible = out.ids == gt_idx + 1
            if isolated_inside(gt_idx, boxes, W, H):
                # Nothing else projects onto its box and it is inside the frame, so the visible
                # mask is the whole silhouette: the extra render would give the same pixels.
                full, offset = visible, (0, 0)
            else:
                full, offset = self.renderer.full_mask(self.K, p)
            gts.append(bop_writer.gt_entry(p.R, p.t, self.obj_ids[p.mesh]))
            infos.append(bop_writer.gt_info_entry(full, offset, visible, W, H))
            bop_writer.write_mask(sdir / "mask_visib" / f"{im_id:06d}_{gt_idx:06d}.png", visible, cfg.png_level)
        bop_writer.write_rgb(sdir / "rgb" / f"{im_id:06d}.{cfg.image_format}", rgb, cfg.png_level)
        if cfg.with_depth:
            bop_writer.write_depth(sdir / "depth" / f"{im_id:06d}.png", out.depth, DEPTH_SCALE, cfg.png_level)
        return gts, infos


def isolated_inside(i: int, boxes: list[tuple[float, float, float, float]], width: int, height: int) -> bool:
    x0, y0, x1, y1 = boxes[i]
    if x0 < 0 or y0 < 0 or x1 > width - 1 or y1 > height - 1:
        return False
    for j, (a0, b0, a1, b1) in enumerate(boxes):
        if j != i and a0 <= x1 + 1 and x0 <= a1 + 1 and b0 <= y1 + 1 and y0 <= b1 + 1:
            return False
    return True


_WORKER: _Worker | None = None


def _init_worker(models: list[ObjectModel], diameters: list[float], cfg: SynthConfig, root: str) -> None:
    global _WORKER
    from poselectr.synth.render import limit_render_threads

    limit_render_threads(1)  # one process per core already; llvmpipe threads would oversubscribe
    _WORKER = _Worker(models, diameters, cfg, root)


def _run_task(task: tuple[SplitSpec, int, int, int]) -> list[tuple[str, int, int, list, list]]:
    split, scene_id, start, stop = task
    assert _WORKER is not None
    return [(split.name, scene_id, im, *_WORKER.image(split, scene_id, im)) for im in range(start, stop)]


# --------------------------------------------------------------------------------- the run


def _scenes(split: SplitSpec, per_scene: int) -> list[tuple[int, int]]:
    """(scene_id, number of images) of a split."""
    n_scenes = math.ceil(split.images / per_scene) if split.images else 0
    return [(s, min(per_scene, split.images - s * per_scene)) for s in range(n_scenes)]


def _tasks(cfg: SynthConfig) -> Iterator[tuple[SplitSpec, int, int, int]]:
    for split in cfg.splits:
        for scene_id, n in _scenes(split, cfg.images_per_scene):
            for start in range(0, n, TASK_IMAGES):
                yield split, scene_id, start, min(n, start + TASK_IMAGES)


def prepare_root(root: Path, cfg: SynthConfig, overwrite: bool) -> None:
    """Make the output folder, refusing to mix with an earlier dataset unless asked to replace it."""
    root = Path(root)
    ours = [root / n for n in OUTPUT_NAMES] + [root / s.name for s in cfg.splits]
    existing = [p for p in ours if p.exists()]
    if existing and not overwrite:
        raise PoselectrError(
            f"{root} already holds a dataset ({', '.join(p.name for p in existing)}); "
            f"pass --overwrite to replace it or choose another output folder"
        )
    for p in existing:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    root.mkdir(parents=True, exist_ok=True)
    for split in cfg.splits:
        for scene_id, _ in _scenes(split, cfg.images_per_scene):
            sdir = bop_writer.scene_dir(root, split.name, scene_id)
            for sub in ("rgb", "mask_visib") + (("depth",) if cfg.with_depth else ()):
                (sdir / sub).mkdir(parents=True, exist_ok=True)


def _folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def generate(
    root: Path,
    models: list[ObjectModel],
    cfg: SynthConfig,
    workers: int = 2,
    overwrite: bool = False,
    progress: bool = True,
) -> SynthReport:
    """Render the dataset described by `cfg` with `models` as its objects into `root`.

    Args:
        root: dataset root folder.
        models: the objects (object id: the model's BOP id, else its position + 1).
        cfg: what to render.
        workers: processes; 1 renders in this process (no spawn cost, used by the tests).
        overwrite: replace an existing dataset in `root`.
        progress: show a tqdm progress bar.
    """
    from tqdm import tqdm

    cfg.check()
    if not models:
        raise PoselectrError("no objects to render; use the built-in set or --models DIR")
    object_ids(models)  # fails before any file is written
    root = Path(root)
    prepare_root(root, cfg, overwrite)
    bop_writer.write_models(root, models)
    K = cfg.camera()
    bop_writer.write_camera(root, K, cfg.width, cfg.height, DEPTH_SCALE)
    _write_info(root, models, cfg)

    expected = {(s.name, sid): n for s in cfg.splits for sid, n in _scenes(s, cfg.images_per_scene)}
    pending: dict[tuple[str, int], dict[int, tuple[list, list]]] = {key: {} for key in expected}
    targets: list[dict[str, int]] = []
    counts = {s.name: 0 for s in cfg.splits}
    instances = {s.name: 0 for s in cfg.splits}
    tasks = list(_tasks(cfg))
    diameters = [m.diameter for m in models]
    total = sum(s.images for s in cfg.splits)

    def collect(results: list[tuple[str, int, int, list, list]]) -> None:
        for split, scene_id, im_id, gts, infos in results:
            pending[(split, scene_id)][im_id] = (gts, infos)
            counts[split] += 1
            instances[split] += len(gts)
            if len(pending[(split, scene_id)]) == expected[(split, scene_id)]:
                _write_scene(root, split, scene_id, pending.pop((split, scene_id)), K, targets)

    t0 = time.perf_counter()
    with tqdm(total=total, unit="img", disable=not progress, desc="synth") as bar:
        if workers <= 1:
            for res in _run_local(models, diameters, cfg, root, tasks):
                collect(res)
                bar.update(len(res))
        else:
            import multiprocessing as mp

            # spawn, not fork: a forked child would inherit the parent's process state (and any GL
            # or thread-pool state) mid-flight; each child opens its own EGL context.
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(models, diameters, cfg, str(root))) as pool:
                for res in pool.imap_unordered(_run_task, tasks):
                    collect(res)
                    bar.update(len(res))
    seconds = time.perf_counter() - t0
    if any(s.name == "test" for s in cfg.splits):
        targets.sort(key=lambda d: (d["scene_id"], d["im_id"], d["obj_id"]))
        (root / "test_targets_bop19.json").write_text(json.dumps(targets) + "\n")
    size = sum(_folder_bytes(root / s.name) for s in cfg.splits if (root / s.name).exists())
    return SynthReport(root=root, images=counts, instances=instances, seconds=seconds, bytes=size)


def _run_local(
    models: list[ObjectModel], diameters: list[float], cfg: SynthConfig, root: Path, tasks: list
) -> Iterator[list]:
    """Run the tasks in this process with a worker of its own (restored afterwards)."""
    global _WORKER
    worker = _Worker(models, diameters, cfg, str(root))
    previous, _WORKER = _WORKER, worker
    try:
        for task in tasks:
            yield _run_task(task)
    finally:
        _WORKER = previous
        worker.renderer.release()


def _write_scene(
    root: Path, split: str, scene_id: int, images: dict[int, tuple[list, list]], K: np.ndarray, targets: list
) -> None:
    sdir = bop_writer.scene_dir(root, split, scene_id)
    cam = {"cam_K": [float(x) for x in K.reshape(9)], "depth_scale": DEPTH_SCALE}
    bop_writer.write_bop_json(sdir / "scene_gt.json", {im: g for im, (g, _) in images.items()})
    bop_writer.write_bop_json(sdir / "scene_gt_info.json", {im: i for im, (_, i) in images.items()})
    bop_writer.write_bop_json(sdir / "scene_camera.json", dict.fromkeys(images, cam))
    if split == "test":
        # BOP19 targets: instances at least 10% visible, counted per object and image.
        for im in sorted(images):
            gts, infos = images[im]
            per_obj: dict[int, int] = {}
            for g, i in zip(gts, infos):
                if i["visib_fract"] >= 0.1:
                    per_obj[g["obj_id"]] = per_obj.get(g["obj_id"], 0) + 1
            for obj_id in sorted(per_obj):
                targets.append({"im_id": im, "inst_count": per_obj[obj_id], "obj_id": obj_id, "scene_id": scene_id})


def _write_info(root: Path, models: list[ObjectModel], cfg: SynthConfig) -> None:
    """synth_info.json: how the dataset was made (BOP tools ignore it; our reader takes names)."""
    from poselectr import __version__

    info: dict[str, Any] = {
        "generator": "poselectr synth",
        "version": __version__,
        "config": asdict(cfg),
        "objects": [
            {"obj_id": i, "name": m.name, "symmetric": m.symmetric, "diameter_m": round(m.diameter, 6)}
            for i, m in zip(object_ids(models), models)
        ],
    }
    (root / "synth_info.json").write_text(json.dumps(info, indent=2) + "\n")
