"""The outline points a model file carries for tracking (`runtime.metadata.ObjectInfo.outline`).

At any pose, the box of the object's projected silhouette is the box of its convex hull's
projected vertices (a projection maps the hull onto the hull of the image points), so the hull's
vertices carry everything the tracker needs to centre a box where a detector would. A
scanned mesh's hull has thousands of vertices; farthest-point sampling keeps a spread of them.
"""

from __future__ import annotations

import numpy as np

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
