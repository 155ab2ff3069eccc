"""Training crops rendered on the fly: endless data at the cost of a small window per crop.

The offline path renders a 640x480 frame, writes it as PNG, and decodes the whole frame again for
every crop (6.4 ms of the 8 ms a crop cost). Here a scene is drawn exactly as the data engine
draws one (`scenes.sample_scene`: the same depths, occluders, lights and objects per image),
rendered at full frame with the same renderer, and each of its annotated objects gives one
training crop, cut by the runtime's own `crop` around the visible box: the pixels and the
resampling are those of the test split and of the deployed runtime, only never written to disk.
Rendering costs per triangle far more than per pixel on llvmpipe, so a window around one object
costs nearly what the frame costs; one frame for all its objects is the cheap way. Backgrounds
come from a pool (procedural, or photos where the scene distribution asks) redrawn every epoch
(each costs 8 ms once per ~100 frames instead of once per frame), flipped at random.

Items are seeded: item i is object i % k of scene i // k (with `crops_per_object` c: object
(i // c) % k of scene i // (k c)), and scene s of epoch e is drawn from
the generator (seed, e, s), so resume stays exact. Consecutive items of one scene reuse its
render (the trainer feeds an online set in order: every scene is new anyway). The item dict has
the same keys as `PoseCropDataset`'s, plus the coordinate head's targets when `coord_grid` > 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from poselectr.data.augment import ColorAugment
from poselectr.data.coordinates import crop_model_coordinates
from poselectr.data.dataset import IMAGENET_MEAN, IMAGENET_STD
from poselectr.synth.generate import isolated_inside
from poselectr.synth.objects import ObjectModel, builtin_objects, load_user_mesh, occluder_shapes
from poselectr.synth.scenes import SceneParams, sample_scene, scene_background, sensor_effects
from runtime.errors import PoselectrError
from runtime.geometry import TRANSLATION_MODES, encode_rotation, encode_translation, square_box
from runtime.preprocess import crop as runtime_crop

BACKGROUND_POOL = 128  # full-frame backgrounds per epoch (~118 MB at 640x480)
MAX_REDRAWS = 20  # scenes redrawn when every object of one is (almost) hidden


def dataset_meshes(root: str | Path) -> tuple[list[int], list[ObjectModel]]:
    """The meshes of a BOP dataset root, by object id.

    A dataset made by `poselectr synth` from the built-ins gets the built-in meshes themselves
    (the exact vertices, normals and paint its images were rendered with); any other root gets
    its `models/obj_*.ply` files read in mm, as BOP publishes them.
    """
    root = Path(root)
    info_path = root / "synth_info.json"
    if info_path.is_file():
        info = json.loads(info_path.read_text())
        from poselectr.synth.objects import BUILTIN

        names = [o["name"] for o in info.get("objects", [])]
        if names and all(n in BUILTIN for n in names):
            return [int(o["obj_id"]) for o in info["objects"]], builtin_objects(names)
    files = sorted((root / "models").glob("obj_*.ply"))
    if not files:
        raise PoselectrError(f"no models/obj_*.ply in {root}: online rendering needs the meshes")
    ids = [int(p.stem.split("_")[1]) for p in files]
    return ids, [load_user_mesh(p, "mm", seed=i) for i, p in enumerate(files)]


def scene_distribution(root: str | Path) -> tuple[SceneParams, np.ndarray, int, int, int]:
    """(scene params, K (3, 3) [px], width, height, objects per image) from a root's
    synth_info.json, or the engine's defaults for a root that has none."""
    from poselectr.synth.generate import LINEMOD_K

    path = Path(root) / "synth_info.json"
    if not path.is_file():
        return SceneParams(), np.array(LINEMOD_K), 640, 480, 3
    cfg = json.loads(path.read_text())["config"]
    sp = cfg.get("scene", {})
    params = SceneParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in sp.items()})
    per_image = max((s.get("objects_per_image", 1) for s in cfg.get("splits", [])), default=3)
    return params, np.array(cfg["K"], dtype=np.float64), int(cfg["width"]), int(cfg["height"]), int(per_image)


def training_camera_roll(root: str | Path) -> tuple[float, float] | None:
    """(lo, hi) camera roll [deg] of the views rendered for `root` (its synth_info.json):
    (-180, 180) for uniform rotations, the roll range for upright views; None for a root the
    engine did not render (real data: its rolls are whatever the photographer held)."""
    if not (Path(root) / "synth_info.json").is_file():
        return None
    params = scene_distribution(root)[0]
    return (-180.0, 180.0) if params.view == "uniform" else tuple(float(v) for v in params.roll_range)


class OnlineCropDataset(torch.utils.data.Dataset):
    """`length` training crops per epoch from freshly drawn and rendered scenes.

    Args:
        meshes: the annotated objects' meshes, in `obj_ids` order.
        obj_ids: their BOP ids (`obj_index` is the position in this sorted list).
        length: items per epoch (any number: every scene is new).
        K: (3, 3) camera matrix [px] of the frames.
        width, height: frame size [px].
        objects_per_image: annotated objects per scene, k (each gives one crop).
        scene: the scene distribution.
        input_size, translation, rotation, scale_jitter, shift_jitter, augment, min_visib, seed: as
            `PoseCropDataset` (train=True).
        occluders: draw the occluder shapes the data engine draws.
        crops_per_object: crops cut from each rendered object (each with its own box jitter and
            colour augmentation): 2 halves the rendering per crop, as a dataset read twice would.
        coord_grid: also give each item the coordinate head's targets on a coord_grid x
            coord_grid grid of its crop (`data.coordinates`): "coords" (3, g, g) model
            coordinates [m] and "coord_visible" (g, g) visible fractions; 0: none (no depth read).
    """

    ordered = True  # read in index order: consecutive items share a scene's render

    def __init__(
        self, meshes: list[ObjectModel], obj_ids: list[int], *, length: int, K: np.ndarray,
        width: int = 640, height: int = 480, objects_per_image: int = 3,
        scene: SceneParams | None = None, input_size: int = 128, translation: str = "site",
        rotation: str = "allocentric",
        scale_jitter: tuple[float, float] = (1.0, 1.5), shift_jitter: float = 0.15,
        augment: ColorAugment | None | bool = None, min_visib: float = 0.1, occluders: bool = True,
        crops_per_object: int = 1, coord_grid: int = 0, seed: int = 0,
    ) -> None:
        if translation not in TRANSLATION_MODES:
            raise PoselectrError(f"unknown translation mode {translation!r}; choose one of {TRANSLATION_MODES}")
        if len(meshes) != len(obj_ids) or not meshes:
            raise PoselectrError("online rendering needs one mesh per object id")
        order = np.argsort(obj_ids)
        self.meshes = [meshes[i] for i in order]
        self.obj_ids = [int(obj_ids[i]) for i in order]
        self.length = int(length)
        self.K = np.asarray(K, dtype=np.float64)
        self.width, self.height = int(width), int(height)
        self.objects_per_image = max(1, min(int(objects_per_image), len(meshes)))
        self.scene = scene or SceneParams()
        self.input_size = int(input_size)
        self.translation = translation
        self.rotation = rotation
        self.scale_jitter = (float(scale_jitter[0]), float(scale_jitter[1]))
        self.shift_jitter = float(shift_jitter)
        self.augment = (ColorAugment() if augment is None else augment) or None
        self.min_visib = float(min_visib)
        self.use_occluders = bool(occluders)
        self.crops_per_object = max(1, int(crops_per_object))
        self.coord_grid = int(coord_grid)
        if self.coord_grid < 0:
            raise PoselectrError(f"coord_grid is a number of cells per side (0: off), got {coord_grid}")
        self.seed = int(seed)
        self.epoch = 0
        self.diameters = [m.diameter for m in self.meshes]
        self._mean = np.array(IMAGENET_MEAN, dtype=np.float32)
        self._inv_std = 1.0 / np.array(IMAGENET_STD, dtype=np.float32)
        self._reset()

    def _reset(self) -> None:
        self._renderer = None  # made lazily in each worker process (an EGL context each)
        self._pool: dict[int, np.ndarray] = {}
        self._pool_epoch = -1
        self._scene_key: tuple[int, int] | None = None
        self._scene: dict | None = None

    def __len__(self) -> int:
        return self.length

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for k in ("_renderer", "_pool", "_pool_epoch", "_scene_key", "_scene"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset()

    def _setup(self) -> None:
        from poselectr.synth.render import Renderer

        self._occluders = occluder_shapes() if self.use_occluders else []
        self._all_diameters = self.diameters + [1.0] * len(self._occluders)
        self._renderer = Renderer(self.meshes + self._occluders, self.width, self.height)

    def _background(self, j: int) -> np.ndarray:
        if self._pool_epoch != self.epoch:
            self._pool, self._pool_epoch = {}, self.epoch
        if j not in self._pool:
            rng = np.random.default_rng((self.seed, self.epoch, j, 31337))
            self._pool[j] = scene_background(rng, self.width, self.height, self.scene)
        return self._pool[j]

    def _render_scene(self, scene: int) -> dict:
        """Draw and render scene `scene` of this epoch; keep what its crops need."""
        if self._renderer is None:
            self._setup()
        W, H, K, r = self.width, self.height, self.K, self._renderer
        n = len(self.meshes)
        rng = np.random.default_rng((self.seed, self.epoch, int(scene)))
        for _ in range(MAX_REDRAWS):
            chosen = [int(c) for c in rng.choice(n, size=self.objects_per_image, replace=False)]
            spec = sample_scene(rng, chosen, self._all_diameters, K, W, H, self.scene,
                                len(self._occluders), n)
            bg = self._background(int(rng.integers(BACKGROUND_POOL)))
            fx, fy = rng.random(2) < 0.5
            bg = np.ascontiguousarray(bg[::-1 if fy else 1, ::-1 if fx else 1])
            out = r.render(K, spec.placements, bg, spec.light, spec.ids, with_depth=self.coord_grid > 0)
            rgb = sensor_effects(out.rgb, rng) if self.scene.sensor else out.rgb
            boxes = [r.projected_bbox(K, p) for p in spec.placements]
            usable = []
            for k, p in enumerate(spec.objects):
                visible = out.ids == k + 1
                px = int(np.count_nonzero(visible))
                if px == 0:
                    continue
                if self.min_visib > 0 and not isolated_inside(k, boxes, W, H):
                    full, _ = r.full_mask(K, p)
                    if px < self.min_visib * max(int(np.count_nonzero(full)), 1):
                        continue
                cols = np.flatnonzero(visible.any(axis=0))
                rows = np.flatnonzero(visible.any(axis=1))
                usable.append((k, (float(cols[0]), float(rows[0]), float(cols[-1] - cols[0]),
                                   float(rows[-1] - rows[0]))))
            if usable:
                return {"rgb": rgb, "objects": spec.objects, "usable": usable, "ids": out.ids,
                        "depth": out.depth}
        raise PoselectrError(f"{MAX_REDRAWS} scenes in a row left every object under "
                             f"{self.min_visib:.0%} visible; lower the occluder rate")

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        k, c = self.objects_per_image, self.crops_per_object
        key = (self.epoch, int(i) // (k * c))
        if self._scene_key != key:
            self._scene, self._scene_key = self._render_scene(key[1]), key
        sc = self._scene
        # Object (i // c) % k of the scene; a hidden one is replaced by a visible one of the scene.
        slot, (bx, by, bw, bh) = sc["usable"][(int(i) // c % k) % len(sc["usable"])]
        rng = np.random.default_rng((self.seed, self.epoch, int(i), 1))
        bw, bh = max(bw, 1.0), max(bh, 1.0)
        box = square_box(bx, by, bw, bh, rng.uniform(*self.scale_jitter))
        box[:2] += rng.uniform(-self.shift_jitter, self.shift_jitter, size=2) * max(bw, bh)
        crop = runtime_crop(sc["rgb"], box, self.input_size)  # RGB, as the dataset's crops
        x = self.augment(crop, rng) if self.augment is not None else crop.astype(np.float32) / 255.0
        x = (x - self._mean) * self._inv_std
        target = sc["objects"][slot]
        R, t = np.asarray(target.R, np.float64), np.asarray(target.t, np.float64)
        code = encode_translation(t, self.K, box, self.translation)
        obj_index = int(target.mesh)
        item = {}
        if self.coord_grid:
            coords, visible = crop_model_coordinates(sc["depth"], sc["ids"], slot + 1, self.K, R, t,
                                                     box, self.coord_grid)
            item = {"coords": torch.from_numpy(coords), "coord_visible": torch.from_numpy(visible)}
        return item | {
            "image": torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32)),
            "obj_index": torch.tensor(obj_index, dtype=torch.int64),
            "obj_id": torch.tensor(self.obj_ids[obj_index], dtype=torch.int64),
            "R": torch.from_numpy(R.astype(np.float32)),
            "t": torch.from_numpy(t.astype(np.float32)),
            "target": torch.from_numpy(np.concatenate([encode_rotation(R, t, self.rotation).reshape(9),
                                                       code]).astype(np.float32)),
            "K": torch.from_numpy(self.K.astype(np.float32)),
            "box": torch.from_numpy(box.astype(np.float32)),
            "scene_id": torch.tensor(key[1], dtype=torch.int64),
            "im_id": torch.tensor(self.epoch, dtype=torch.int64),
            "gt_index": torch.tensor(slot, dtype=torch.int64),
            "score": torch.tensor(1.0, dtype=torch.float32),
        }
