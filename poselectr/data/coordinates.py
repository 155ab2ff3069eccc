"""Dense targets for the coordinate head: which model point each cell of a crop sees.

A rendered depth map and instance map give, for every pixel of the object, its camera-frame
point (depth back-projected through K) and so its model-frame point under the true pose. The
crop is the runtime's (`geometry.crop_matrix`), so cell (i, j) of the target is the crop's
region the network's cell (i, j) looks at.
"""

from __future__ import annotations

import numpy as np


def crop_model_coordinates(
    depth: np.ndarray, ids: np.ndarray, instance: int, K: np.ndarray, R: np.ndarray,
    t: np.ndarray, square: np.ndarray, grid: int, samples: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell mean model coordinates of the visible object in a square crop.

    Args:
        depth: (H, W) depth along the camera z axis [m] (0 where nothing is drawn).
        ids: (H, W) instance ids; pixels of the object are those equal to `instance`.
        K: (3, 3) camera matrix [px].
        R, t: the object's pose, camera from model: (3, 3) and (3,) [m].
        square: (3,) crop box (cx, cy, side) [px] as `geometry.square_box` gives it.
        grid: cells per crop side (the output is grid x grid).
        samples: frame pixels sampled per cell side (nearest pixel to each sample point).

    Returns:
        coords: (3, grid, grid) float32 mean model coordinates [m] of the object's visible
            samples in each cell (0 where it has none).
        visible: (grid, grid) float32 fraction of each cell's samples on the visible object.
    """
    cx, cy, side = (float(v) for v in square)
    n = grid * samples
    # sample points in crop units (0..1) -> the nearest frame pixel (the crop's half-pixel
    # offset, side / (2 S) frame pixels, is far below a cell's side / grid)
    f = (np.arange(n) + 0.5) / n
    u = np.floor(cx - 0.5 * side + side * f + 0.5).astype(np.int64)  # pixel i spans [i - .5, i + .5)
    v = np.floor(cy - 0.5 * side + side * f + 0.5).astype(np.int64)
    H, W = ids.shape
    uu, vv = np.meshgrid(u, v)  # (n, n): row = v, column = u
    inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    uc, vc = np.clip(uu, 0, W - 1), np.clip(vv, 0, H - 1)
    on = inside & (ids[vc, uc] == instance)
    z = np.where(on, depth[vc, uc], 0.0).astype(np.float64)
    on &= z > 0
    x_cam = np.stack([(uc - K[0, 2]) * z / K[0, 0], (vc - K[1, 2]) * z / K[1, 1], z], axis=-1)
    x_model = (x_cam - np.asarray(t, dtype=np.float64)) @ np.asarray(R, dtype=np.float64)  # R^T (X - t)
    x_model *= on[..., None]
    cells = on.reshape(grid, samples, grid, samples).sum(axis=(1, 3)).astype(np.float64)
    sums = x_model.reshape(grid, samples, grid, samples, 3).sum(axis=(1, 3))
    coords = sums / np.maximum(cells, 1.0)[..., None]
    return (np.ascontiguousarray(coords.transpose(2, 0, 1), dtype=np.float32),
            (cells / samples**2).astype(np.float32))
