"""`poselectr synth`: render a synthetic BOP dataset (train and held-out test splits)."""

from __future__ import annotations

import argparse

HELP = "render a synthetic 6D pose dataset in BOP format (OpenGL through headless EGL)"

# Split sizes (and for `lmo` the scene distribution) per preset; explicit flags override them.
# `benchmark` is the training set the trainer reads by default: all built-ins, 3 objects per
# image, test scenes from another seed stream (see docs/RESULTS.md, "Synthetic data"). `lmo` aims
# renders of real meshes at real photos: LM-O's depths and viewpoints (objects standing on a
# table, seen from -14 to 89 deg elevation), clutter, photo backgrounds, highlights and camera
# effects; with --online training its train split is the validation set.
PRESETS: dict[str, dict[str, object]] = {
    "default": {"train_images": 1000, "test_images": 100, "images_per_scene": 500, "objects_per_image": 3},
    "benchmark": {"train_images": 16000, "test_images": 800, "images_per_scene": 500, "objects_per_image": 3},
    "lmo": {"train_images": 600, "test_images": 600, "images_per_scene": 300, "objects_per_image": 6,
            "depth_min": 0.35, "depth_max": 1.5, "occluders": 0.5, "view": "upright", "separation": 0.45,
            "photo_backgrounds": 0.5, "specular": 0.6, "tint_jitter": 0.2, "sensor": True},
    "tiny": {"train_images": 24, "test_images": 8, "images_per_scene": 12, "objects_per_image": 2,
             "width": 160, "height": 120},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="data/synth", help="dataset root to write (default: data/synth)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="default", help="split sizes (flags below override)")
    p.add_argument("--builtin", default=None,
                   help="built-in objects: 'all', 'none' or names (block,can,cone,capsule,ring,ell,mug,pyramid,"
                        "dumbbell); default all, or none when --models is given")
    p.add_argument("--models", default=None,
                   help="folder of meshes (.ply/.obj; ids follow the built-ins), or a BOP models folder "
                        "(models_info.json + obj_XXXXXX.ply: keeps its ids, symmetries and mm unit)")
    p.add_argument("--models-unit", choices=("mm", "m"), default="mm", help="unit of plain --models meshes")
    p.add_argument("--names", default=None,
                   help="comma-separated names of the --models objects, in id order (e.g. ape,can,...)")
    p.add_argument("--train-images", type=int, default=None)
    p.add_argument("--test-images", type=int, default=None)
    p.add_argument("--images-per-scene", type=int, default=None)
    p.add_argument("--objects-per-image", type=int, default=None, help="annotated objects per training image")
    p.add_argument("--test-objects-per-image", type=int, default=None, help="per test image (default: as train)")
    p.add_argument("--occluders", type=float, default=None,
                   help="chance that an object gets a distractor shape in front of it (0 disables; default 0.3)")
    p.add_argument("--view", choices=("uniform", "upright"), default=None,
                   help="rotations: uniform on SO(3) (default), or upright (seen from -14..89 deg above "
                        "the model's x-y plane, as objects on a table)")
    p.add_argument("--photo-backgrounds", type=float, default=None,
                   help="chance of a photo background instead of a procedural one (default 0)")
    p.add_argument("--sensor", action=argparse.BooleanOptionalAction, default=None,
                   help="camera effects on each frame: white balance, noise, blur, JPEG (default off)")
    p.add_argument("--width", type=int, default=None, help="image width [px] (default 640)")
    p.add_argument("--height", type=int, default=None, help="image height [px] (default 480)")
    p.add_argument("--fx", type=float, default=None, help="focal length [px] (default LINEMOD's, scaled to the size)")
    p.add_argument("--fy", type=float, default=None)
    p.add_argument("--cx", type=float, default=None)
    p.add_argument("--cy", type=float, default=None)
    p.add_argument("--depth-min", type=float, default=None, help="nearest object distance [m] (default 0.35)")
    p.add_argument("--depth-max", type=float, default=None, help="farthest object distance [m] (default 0.9)")
    p.add_argument("--seed", type=int, default=0, help="same seed and flags give identical files")
    p.add_argument("--workers", type=int, default=2, help="rendering processes")
    p.add_argument("--png-compression", type=int, default=1, help="PNG level 0-9 (1: fast, ~3x smaller than 0)")
    p.add_argument("--image-format", choices=("png", "jpg"), default="png", help="rgb/ image format")
    p.add_argument("--depth", action="store_true", help="also write depth/ (uint16 PNG, 0.1 mm units)")
    p.add_argument("--contact-sheet", default=None, metavar="FILE", help="also write a PNG grid of annotated images")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace):
    """The SynthConfig the flags describe (preset values where a flag was not given)."""
    from poselectr.synth.generate import SplitSpec, SynthConfig, scaled_linemod_k
    from poselectr.synth.scenes import SceneParams

    preset = PRESETS[args.preset]

    def pick(name: str, default: int) -> int:
        v = getattr(args, name, None)
        return int(v) if v is not None else int(preset.get(name, default))

    base = SceneParams()

    def scene_value(name: str, default):
        v = getattr(args, name, None)
        return v if v is not None else preset.get(name, default)

    width, height = pick("width", 640), pick("height", 480)
    (fx, _, cx), (_, fy, cy), _ = scaled_linemod_k(width, height)
    K = (
        (args.fx if args.fx is not None else fx, 0.0, args.cx if args.cx is not None else cx),
        (0.0, args.fy if args.fy is not None else (args.fx if args.fx is not None else fy),
         args.cy if args.cy is not None else cy),
        (0.0, 0.0, 1.0),
    )
    occluders = float(scene_value("occluders", base.occluder_prob))
    opi = pick("objects_per_image", 3)
    test_opi = args.test_objects_per_image if args.test_objects_per_image is not None else opi
    splits = tuple(
        s for s in (SplitSpec("train", pick("train_images", 1000), opi),
                    SplitSpec("test", pick("test_images", 100), test_opi))
        if s.images > 0
    )
    return SynthConfig(
        width=width,
        height=height,
        K=K,
        splits=splits,
        images_per_scene=pick("images_per_scene", 500),
        seed=args.seed,
        scene=SceneParams(
            depth_range=(float(scene_value("depth_min", base.depth_range[0])),
                         float(scene_value("depth_max", base.depth_range[1]))),
            occluder_prob=max(0.0, float(occluders)), view=str(scene_value("view", base.view)),
            separation=float(preset.get("separation", base.separation)),
            tint_jitter=float(preset.get("tint_jitter", base.tint_jitter)),
            specular=(0.0, float(preset.get("specular", base.specular[1]))),
            photo_backgrounds=float(scene_value("photo_backgrounds", base.photo_backgrounds)),
            sensor=bool(scene_value("sensor", base.sensor))),
        png_level=args.png_compression,
        image_format=args.image_format,
        with_depth=args.depth,
        occluders=occluders > 0,
    )


def load_models(args: argparse.Namespace):
    """Built-in objects then user meshes, in object-id order."""
    from pathlib import Path

    from poselectr.synth.objects import (
        BUILTIN,
        builtin_objects,
        is_bop_models_folder,
        load_bop_models,
        load_user_meshes,
    )
    from runtime.errors import PoselectrError

    spec = args.builtin or ("none" if args.models else "all")
    if spec == "all":
        names = list(BUILTIN)
    elif spec == "none":
        names = []
    else:
        names = [n.strip() for n in spec.split(",") if n.strip()]
        unknown = [n for n in names if n not in BUILTIN]
        if unknown:
            raise PoselectrError(f"unknown built-in objects {unknown}; choose from {', '.join(BUILTIN)}, or all/none")
    models = builtin_objects(names)
    if args.models:
        folder = Path(args.models)
        bop = folder.is_dir() and is_bop_models_folder(folder)
        extra = load_bop_models(folder) if bop else load_user_meshes(folder, args.models_unit)
        if getattr(args, "names", None):
            names = [n.strip() for n in args.names.split(",")]
            if len(names) != len(extra) or not all(names):
                raise PoselectrError(f"--names lists {len(names)} names for the {len(extra)} meshes in {folder}")
            for m, n in zip(extra, names):
                m.name = n
        models += extra
    if not models:
        raise PoselectrError("no objects: use --builtin all (the default) or --models DIR")
    return models


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from poselectr.synth.generate import generate

    cfg = build_config(args)
    models = load_models(args)
    report = generate(Path(args.out), models, cfg, workers=args.workers, overwrite=args.overwrite,
                      progress=not args.no_progress)
    n = sum(report.images.values())
    print(
        f"wrote {report.root}: "
        + ", ".join(f"{k} {v} images / {report.instances[k]} instances" for k, v in report.images.items())
        + f"; {len(models)} objects; {report.seconds:.1f} s, {report.images_per_second:.1f} images/s "
        f"({args.workers} workers, {cfg.width}x{cfg.height}), {report.mb_per_1000_images:.0f} MB per 1000 images"
        + ("" if n else " (no images)")
    )
    if args.contact_sheet:
        from poselectr.synth.contact_sheet import write_contact_sheet

        split = cfg.splits[0].name if cfg.splits else "train"
        print(f"contact sheet: {write_contact_sheet(args.contact_sheet, args.out, split)}")
    return 0
