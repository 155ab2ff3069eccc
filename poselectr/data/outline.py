"""The outline points a model file carries for tracking (`runtime.metadata.ObjectInfo.outline`).

At any pose, the box of the object's projected silhouette is the box of its convex hull's
projected vertices (a projection maps the hull onto the hull of the image points), so the hull's
vertices carry everything the tracker needs to centre a box where a detector would. A
scanned mesh's hull has thousands of vertices; farthest-point sampling keeps a spread of them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.errors import PoselectrError
from runtime.metadata import OUTLINE_POINTS


def outline_points(vertices: np.ndarray, n: int = OUTLINE_POINTS) -> np.ndarray:
    """Up to n convex-hull vertices of a mesh, spread out by farthest-point sampling.

    Args:
        vertices: (V, 3) model vertices [m].
        n: how many points at most.

    Returns:
        (min(n, H), 3) float64 points [m], H the hull's vertex count (all vertices when the mesh
        is flat and has no 3D hull); the first is the one farthest from the centroid.
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    try:
        hull = v[np.unique(ConvexHull(v).simplices)]
    except QhullError:  # flat or degenerate: every vertex bounds the projection
        hull = v
    if len(hull) <= n:
        return hull
    chosen = [int(np.argmax(np.linalg.norm(hull - hull.mean(axis=0), axis=1)))]
    dist = np.linalg.norm(hull - hull[chosen[0]], axis=1)
    for _ in range(n - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(hull - hull[chosen[-1]], axis=1))
    return hull[chosen]


def with_outlines(objects: tuple, root: Path, flag: str = "--models", missing_ok: bool = False) -> tuple:
    """`objects` with the outlines of the meshes under BOP root `root` filled in where missing
    (with `missing_ok`, the objects `root` lacks are left without one).

    Raises:
        PoselectrError: `root` lacks one of the objects (unless `missing_ok`), or holds an
            object of another size (the diameters differ by more than 1%: not the meshes the
            model was trained on).
    """
    from dataclasses import replace

    from poselectr.data.bop import BopReader

    reader = BopReader(root)
    out = []
    for o in objects:
        if o.outline:
            out.append(o)
            continue
        if o.obj_id not in reader.objects:
            if missing_ok:
                out.append(o)
                continue
            raise PoselectrError(f"{flag} {root} has no object {o.obj_id} ({o.name}); pass the BOP "
                                 "root the model was trained on")
        theirs = reader.objects[o.obj_id].diameter
        if abs(theirs - o.diameter) > 0.01 * o.diameter:
            raise PoselectrError(f"{flag} {root}: object {o.obj_id} is {theirs * 1000:.1f} mm across "
                                 f"there but {o.diameter * 1000:.1f} mm in the checkpoint; pass the "
                                 "BOP root the model was trained on")
        out.append(replace(o, outline=reader.info(o.obj_id).outline))
    return tuple(out)
