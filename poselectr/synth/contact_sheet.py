"""Contact sheet of a BOP dataset: a grid of images with their boxes and pose axes drawn.

It reads the dataset through `BopReader`, so it shows what a consumer of the files sees: if the
axes sit on the objects and the boxes frame them, poses, camera and boxes agree.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from poselectr.data.bop import BopReader, Instance
from runtime.errors import PoselectrError
from runtime.geometry import project_points


def draw_instances(img: np.ndarray, instances: list[Instance], reader: BopReader, scale: float = 1.0) -> np.ndarray:
    """Draw bbox_obj (green), bbox_visib (yellow), pose axes (x red, y green, z blue) and names.

    Args:
        img: (H, W, 3) uint8 BGR frame, possibly resized by `scale`; drawn on a copy.
        instances: the frame's instances (pixel coordinates of the original frame).
        reader: gives object names and diameters.
        scale: size of `img` relative to the original frame.
    """
    out = img.copy()

    def pt(u: float, v: float) -> tuple[int, int]:
        return int(round(u * scale)), int(round(v * scale))

    for inst in instances:
        x, y, w, h = (float(v) for v in inst.bbox_obj)
        cv2.rectangle(out, pt(x, y), pt(x + w, y + h), (0, 200, 0), 1)
        x, y, w, h = (float(v) for v in inst.bbox_visib)
        cv2.rectangle(out, pt(x, y), pt(x + w, y + h), (0, 230, 255), 1)
        info = reader.objects[inst.obj_id]
        a = 0.5 * info.diameter
        pts = project_points(np.array([[0, 0, 0], [a, 0, 0], [0, a, 0], [0, 0, a]]), inst.R, inst.t, inst.K)
        for k, color in ((1, (0, 0, 255)), (2, (0, 255, 0)), (3, (255, 0, 0))):
            cv2.line(out, pt(*pts[0]), pt(*pts[k]), color, 2, cv2.LINE_AA)
        x, y = pt(x, y)
        label = f"{inst.obj_id}:{info.name} {inst.visib_fract:.2f}"
        cv2.putText(out, label, (x, max(y - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, label, (x, max(y - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def contact_sheet(
    root: str | Path, split: str = "train", n: int = 8, cols: int = 4, thumb_width: int = 320
) -> np.ndarray:
    """Grid of the split's first `n` images with annotations -> (H, W, 3) uint8 BGR.

    Args:
        root: BOP dataset root.
        split: split folder.
        n: number of images.
        cols: images per row.
        thumb_width: width of each tile [px].
    """
    reader = BopReader(root)
    by_image: dict[tuple[int, int], list[Instance]] = {}
    for inst in reader.instances(split, min_visib=0.0):
        key = (inst.scene_id, inst.im_id)
        if key not in by_image and len(by_image) >= n:
            break
        by_image.setdefault(key, []).append(inst)
    if not by_image:
        raise PoselectrError(f"no annotated images in {Path(root) / split} to draw")
    tiles = []
    for insts in by_image.values():
        img = cv2.imread(str(insts[0].rgb_path), cv2.IMREAD_COLOR)
        if img is None:
            raise PoselectrError(f"cannot decode {insts[0].rgb_path}")
        scale = thumb_width / img.shape[1]
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        img = cv2.resize(img, (thumb_width, int(round(img.shape[0] * scale))), interpolation=interp)
        tiles.append(draw_instances(img, insts, reader, scale))
    th = max(t.shape[0] for t in tiles)
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.full((rows * th + (rows - 1) * 4, cols * thumb_width + (cols - 1) * 4, 3), 255, np.uint8)
    for k, tile in enumerate(tiles):
        r, c = divmod(k, cols)
        y, x = r * (th + 4), c * (thumb_width + 4)
        sheet[y : y + tile.shape[0], x : x + thumb_width] = tile
    return sheet


def write_contact_sheet(path: str | Path, root: str | Path, split: str = "train", n: int = 8, cols: int = 4) -> Path:
    """Write `contact_sheet(...)` as a PNG; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Level 9: a sheet is written once and may be committed, so size beats speed here.
    if not cv2.imwrite(str(path), contact_sheet(root, split, n, cols), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise PoselectrError(f"could not write {path}; choose a .png path in a writable folder")
    return path
