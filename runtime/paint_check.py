"""Near-symmetries told apart by paint: of the rotations that map an object's shape onto itself
but not its texture, keep the one whose paint best matches the crop.

A dumbbell is a solid of revolution about its bar; only its paint fixes the spin, and the
network reads the spin badly (on validation the shipped edge model was over 20 deg off on 84% of
its dumbbell crops, 96% of those spins about the bar). Any spin about the bar leaves the
silhouette as it is, so the crop says which spin is right only through colour: project the
object's painted surface points at each candidate pose (the estimate composed with one of the
shape's own symmetries, `ObjectInfo.spins`) and compare their paint with the crop's pixels.

The comparison is a normalised cross-correlation over the visible points, per colour channel and
averaged: invariant to any gain and offset on each channel (the light's level and colour, a
camera's white balance) and to the network input's normalisation. A candidate
replaces the estimate only when it beats it by `MARGIN`, so a crop whose paint says nothing
(too small, occluded, dark) keeps the network's rotation.

Pure numpy; the runtime applies it to the crops the network saw.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from runtime.geometry import crop_matrix

# correlation a candidate must gain over the estimate to replace it (chosen on validation
# scenes: docs/RESULTS.md, "Near-symmetries told apart by paint")
MARGIN = 0.05
# a crop cell of this many pixels keeps only the points nearest the camera in it (a coarse
# z-buffer: a mug's far wall behind its near one, a ring's far side behind its near side)
CELL_PX = 4
MIN_POINTS = 30
# points seen this obliquely or more (cos of the angle between normal and view ray under this)
# are left out: near the silhouette a pixel mixes the object's paint with what lies behind
FACING_COS = 0.4


def visible_points(z: np.ndarray, facing: np.ndarray, uv: np.ndarray, size: int,
                   depth_tolerance: float) -> np.ndarray:
    """Which projected points the camera sees, per pose: facing it, inside the crop, and not
    behind a nearer point of the same coarse crop cell.

    Args:
        z: (M, N) the points' depths in camera coordinates at M poses [m].
        facing: (M, N) whether each point's normal faces the camera.
        uv: (M, N, 2) their pixel coordinates in the crop; size: the crop's side [px].
        depth_tolerance: [m] how far behind a cell's nearest point a point still counts as seen.

    Returns:
        (M, N) bool.
    """
    M = z.shape[0]
    ok = facing & (z > 0) & np.all((uv >= 0.0) & (uv <= size - 1.0), axis=2)
    if not ok.any():
        return ok
    n = size // CELL_PX + 1
    cells = (np.where(ok[..., None], uv, 0.0) // CELL_PX).astype(np.int64)
    flat = (np.arange(M)[:, None] * n + cells[..., 1]) * n + cells[..., 0]
    nearest = np.full(M * n * n, np.inf)
    np.minimum.at(nearest, flat[ok], z[ok])
    return ok & (z <= nearest[flat] + depth_tolerance)


def _rotated(points: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(M, N, 3): the (N, 3) points turned by each of the (M, 3, 3) rotations, as one GEMM (a
    batched matmul of 3x3 blocks costs numpy 20x more per point)."""
    M, N = len(R), len(points)
    return (points @ R.transpose(2, 0, 1).reshape(3, 3 * M)).reshape(N, M, 3).transpose(1, 0, 2)


def paint_agreement(crop: np.ndarray, K_crop: np.ndarray, R: np.ndarray, t: np.ndarray,
                    paint: np.ndarray, depth_tolerance: float) -> np.ndarray:
    """Normalised cross-correlation between the object's paint at poses (R[m], t) and the crop.

    Args:
        crop: (3, S, S) the crop the network saw (any per-channel affine normalisation).
        K_crop: (3, 3) the crop's camera matrix [px].
        R: (M, 3, 3) rotations to test; t: (3,) the translation [m].
        paint: (N, 9) surface points [m], unit normals and RGB colours (any scale).
        depth_tolerance: see `visible_points` [m].

    Returns:
        (M,) correlations in [-1, 1]; -1 where fewer than `MIN_POINTS` points are seen.
    """
    size = crop.shape[-1]
    M, N = len(R), len(paint)
    points, normals, colours = paint[:, :3], paint[:, 3:6], paint[:, 6:9]
    cam = _rotated(points, R) + t
    uvw = cam.reshape(-1, 3) @ K_crop.T
    z = uvw[:, 2].reshape(M, N)  # K's last row is (0, 0, 1)
    uv = (uvw[:, :2] / np.where(np.abs(uvw[:, 2:]) > 1e-9, uvw[:, 2:], 1e-9)).reshape(M, N, 2)
    # (R n) . (R p + t) = n . p + n . (R^T t): the normals' projection on the ray, as one product
    along_ray = (normals * points).sum(axis=1) + (np.swapaxes(R, 1, 2) @ t) @ normals.T
    facing = along_ray < -FACING_COS * np.linalg.norm(cam, axis=2)
    seen = visible_points(z, facing, uv, size, depth_tolerance)
    count = seen.sum(axis=1)
    px = np.clip(np.round(uv), 0, size - 1).astype(np.int64)
    w = seen.astype(np.float64)
    observed = crop[:, px[..., 1], px[..., 0]].transpose(1, 2, 0).astype(np.float64) * w[..., None]  # (M, N, 3)
    # per channel, from sums over the seen points, each side's mean removed: a gain or offset
    # on any channel (the light's colour, a white balance) leaves it as it is
    n = np.maximum(count, 1)[:, None].astype(np.float64)
    sum_o, sum_e = observed.sum(axis=1), w @ colours  # (M, 3)
    cov = np.einsum("mnc,nc->mc", observed, colours) - sum_o * sum_e / n
    var_o = (observed * observed).sum(axis=1) - sum_o * sum_o / n
    var_e = w @ (colours * colours) - sum_e * sum_e / n
    r = cov / np.sqrt(np.maximum(var_o, 0.0) * np.maximum(var_e, 0.0) + 1e-12)
    return np.where(count >= MIN_POINTS, r.mean(axis=1), -1.0)


def best_spin(crop: np.ndarray, K_crop: np.ndarray, R: np.ndarray, t: np.ndarray, paint: np.ndarray,
              spins: np.ndarray, depth_tolerance: float, margin: float = MARGIN) -> tuple[np.ndarray, int]:
    """The estimate or, where one paints the crop better by `margin`, the best of its spins.

    Args:
        R: (3, 3) the estimate; spins: (M, 3, 3) rotations of the model frame onto itself (the
            shape's symmetries its texture breaks); the candidates are R @ spins[k].
        other arguments: see `paint_agreement`.

    Returns:
        ((3, 3) rotation, index of the chosen spin or -1 for the estimate itself).
    """
    if len(spins) == 0:
        return R, -1
    scores = paint_agreement(crop, K_crop, np.concatenate([R[None], R @ spins]), t, paint, depth_tolerance)
    k = int(np.argmax(scores[1:]))
    if scores[1 + k] > scores[0] + margin:
        return R @ spins[k], k
    return R, -1


def crop_camera(K: np.ndarray, square: np.ndarray, size: int) -> np.ndarray:
    """(3, 3) camera matrix [px] of a crop of side `size` px cut from square box (cx, cy, side)
    [px], the map `runtime.geometry.crop_matrix` gives the crop's warp."""
    return np.vstack([crop_matrix(square, size), [0.0, 0.0, 1.0]]) @ np.asarray(K, dtype=np.float64)


_ARRAYS: dict[int, tuple] = {}


def _arrays(o) -> tuple[np.ndarray, np.ndarray]:
    """(paint (N, 9), spins (M, 3, 3)) of an `ObjectInfo` as arrays, converted once per object (the
    metadata's tuples take 0.4 ms to convert, per frame otherwise)."""
    hit = _ARRAYS.get(id(o))
    if hit is None or hit[0] is not o:  # the ObjectInfo is kept in the entry, so its id stays its own
        if len(_ARRAYS) > 256:
            _ARRAYS.clear()
        hit = _ARRAYS[id(o)] = (o, np.asarray(o.paint, dtype=np.float64),
                                np.asarray(o.spins, dtype=np.float64).reshape(-1, 3, 3))
    return hit[1], hit[2]


def resolve_batch(R: np.ndarray, t: np.ndarray, obj_ids: Sequence[int], crops: np.ndarray, K: np.ndarray,
                  squares: np.ndarray, objects: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """`best_spin` for each row whose object carries paint and spins (`ObjectInfo`).

    Args:
        R: (B, 3, 3); t: (B, 3) [m]; obj_ids: (B,); crops: (B, 3, S, S) the network's inputs, RGB.
        K: (3, 3) or (B, 3, 3) frame camera matrices [px]; squares: (B, 3) crop boxes (cx, cy, side) [px].
        objects: the model's `ObjectInfo`s.

    Returns:
        ((B, 3, 3) rotations, (B,) chosen spin index per row, -1 where the estimate was kept).
    """
    wanted = {int(i) for i in obj_ids}
    by_id = {o.obj_id: (*_arrays(o), 0.02 * o.diameter) for o in objects
             if o.spins and o.paint and o.obj_id in wanted}
    R = np.array(R, dtype=np.float64, copy=True)
    chosen = np.full(len(R), -1, dtype=np.int64)
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(R), 3, 3))
    size = crops.shape[-1]
    for i, oid in enumerate(obj_ids):
        check = by_id.get(int(oid))
        if check is None or not np.all(np.isfinite(R[i])) or not np.all(np.isfinite(t[i])):
            continue
        paint, spins, tolerance = check
        R[i], chosen[i] = best_spin(crops[i], crop_camera(K[i], squares[i], size), R[i], t[i],
                                    paint, spins, tolerance)
    return R, chosen
