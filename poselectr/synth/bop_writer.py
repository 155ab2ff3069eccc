"""Writing the BOP dataset layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md).

Files are in BOP's units (millimetres for models and translations); the code around them works in
metres and converts here. Field names, key order and the JSON shape (one image per line, image ids
as string keys in numeric order) follow bop_toolkit's own writers, so BOP tools read the output.

Layout::

    ROOT/camera.json
    ROOT/models/models_info.json, obj_000001.ply, ...
    ROOT/<split>/<scene:06d>/scene_camera.json, scene_gt.json, scene_gt_info.json,
                             rgb/<im:06d>.png, mask_visib/<im:06d>_<gt:06d>.png,
                             depth/<im:06d>.png (optional)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from poselectr.synth.objects import ObjectModel, object_ids


def scene_dir(root: Path, split: str, scene_id: int) -> Path:
    return Path(root) / split / f"{scene_id:06d}"


def write_ply(path: Path, model: ObjectModel) -> None:
    """Binary PLY in millimetres with normals and vertex colours, as BOP's model files are.

    trimesh writes it: float x, y, z [mm] and nx, ny, nz (the model's own normals, which the
    renderer uses), uchar red, green, blue, alpha (255), then triangles as
    ``list uchar int vertex_indices``, which bop_toolkit's `load_ply` and trimesh read.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices=model.vertices.astype(np.float64) * 1000.0, faces=model.faces,
                           vertex_normals=model.normals, vertex_colors=model.colors, process=False)
    data = mesh.export(file_type="ply", encoding="binary", vertex_normal=True)
    intro, element, rest = data.partition(b"element ")  # ours beside trimesh's comment
    comment = f"comment poselectr synth object {model.name}, units: mm\n".encode("ascii", "replace")
    Path(path).write_bytes(intro + comment + element + rest)


def write_bop_json(path: Path, content: dict[int, Any]) -> None:
    """BOP-style JSON: integer keys as strings in numeric order, one entry per line."""
    lines = [f'  "{k}": {json.dumps(content[k])}' for k in sorted(content)]
    Path(path).write_text("{\n" + ",\n".join(lines) + "\n}\n")


def write_models(root: Path, models: list[ObjectModel]) -> dict[int, dict[str, Any]]:
    """models/obj_XXXXXX.ply and models/models_info.json, under `objects.object_ids`.

    Returns:
        The models_info content (obj_id -> info, millimetres).
    """
    mdir = Path(root) / "models"
    mdir.mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, model in zip(object_ids(models), models):
        write_ply(mdir / f"obj_{obj_id:06d}.ply", model)
        info[obj_id] = model.models_info()
    write_bop_json(mdir / "models_info.json", info)
    return info


def write_camera(root: Path, K: np.ndarray, width: int, height: int, depth_scale: float) -> None:
    """ROOT/camera.json as BOP has it (the dataset's default camera)."""
    cam = {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(depth_scale),
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(height), "width": int(width),
    }
    Path(root, "camera.json").write_text(json.dumps(cam, indent=2) + "\n")


def calc_2d_bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """[x, y, w, h] of pixel coordinates, with w = max - min as bop_toolkit's calc_2d_bbox."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


def gt_entry(R: np.ndarray, t: np.ndarray, obj_id: int) -> dict[str, Any]:
    """One scene_gt.json record: R row-major, t in millimetres.

    Args:
        R: (3, 3) model-to-camera rotation.
        t: (3,) model-to-camera translation [m].
        obj_id: BOP object id.
    """
    return {
        "cam_R_m2c": [float(x) for x in np.asarray(R, dtype=np.float64).reshape(9)],
        "cam_t_m2c": [float(x) * 1000.0 for x in np.asarray(t, dtype=np.float64).reshape(3)],
        "obj_id": int(obj_id),
    }


def gt_info_entry(
    full_mask: np.ndarray, offset: tuple[int, int], visible: np.ndarray, width: int, height: int
) -> dict[str, Any]:
    """One scene_gt_info.json record, as bop_toolkit's calc_gt_info computes it.

    Args:
        full_mask: (h, w) bool silhouette without occlusion, in a window that may reach past
            the frame.
        offset: (ox, oy) frame pixel of the window's top-left pixel.
        visible: (height, width) bool visible part of the object in the frame.
        width, height: frame size [px].

    Returns:
        bbox_obj (whole silhouette, not clipped to the frame, as BOP), bbox_visib, px_count_all
        (whole silhouette), px_count_valid (silhouette pixels inside the frame: synthetic depth
        is valid everywhere), px_count_visib, visib_fract.
    """
    px_all = int(np.count_nonzero(full_mask))
    px_visib = int(np.count_nonzero(visible))
    ox, oy = offset
    h, w = full_mask.shape
    # The part of the window that lies inside the frame.
    x0, y0 = max(0, -ox), max(0, -oy)
    x1, y1 = min(w, width - ox), min(h, height - oy)
    px_valid = int(np.count_nonzero(full_mask[y0:y1, x0:x1])) if x1 > x0 and y1 > y0 else 0
    return {
        "bbox_obj": _mask_bbox(full_mask, ox, oy) if px_visib > 0 else [-1, -1, -1, -1],
        "bbox_visib": _mask_bbox(visible, 0, 0) if px_visib > 0 else [-1, -1, -1, -1],
        "px_count_all": px_all,
        "px_count_valid": px_valid,
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }


def _mask_bbox(mask: np.ndarray, ox: int, oy: int) -> list[int]:
    """calc_2d_bbox of a mask's pixels shifted by (ox, oy), from row/column projections.

    Projections touch each pixel once, where nonzero() would build index arrays of all of them.
    """
    cols = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    if len(cols) == 0:
        return [-1, -1, -1, -1]
    return [int(cols[0]) + ox, int(rows[0]) + oy, int(cols[-1] - cols[0]), int(rows[-1] - rows[0])]


def png_params(level: int) -> list[int]:
    return [cv2.IMWRITE_PNG_COMPRESSION, int(level)]


def write_rgb(path: Path, rgb: np.ndarray, png_level: int = 1, jpg_quality: int = 95) -> None:
    """Write an RGB uint8 image as .png or .jpg (by suffix)."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = png_params(png_level) if str(path).endswith(".png") else [cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)]
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"could not write {path}")


def write_mask(path: Path, mask: np.ndarray, png_level: int = 1) -> None:
    """8-bit 0/255 PNG like BOP's masks; run-length strategy halves the size at the same speed."""
    params = png_params(png_level) + [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255, params):
        raise OSError(f"could not write {path}")


def write_depth(path: Path, depth: np.ndarray, depth_scale: float, png_level: int = 1) -> None:
    """Depth [m] -> uint16 PNG in units of `depth_scale` millimetres (BOP's convention)."""
    d = np.round(depth * 1000.0 / depth_scale)
    if not cv2.imwrite(str(path), np.clip(d, 0, 65535).astype(np.uint16), png_params(png_level)):
        raise OSError(f"could not write {path}")
