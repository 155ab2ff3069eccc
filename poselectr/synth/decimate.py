"""Lighter meshes for rendering training data: quadric edge collapse to a face budget.

The software rasteriser (llvmpipe) pays per triangle far more than per pixel, and scanned meshes
carry far more triangles than a 640x480 frame can show: the 8 LM-O meshes hold 214k faces, and a
scene of six of them cost 158-182 ms of one core to render; at 8,000 faces per object 87 ms, at
4,000 69 ms (per-pixel work is the floor, about 50 ms). Only the training renders use this: the
held-out test scenes, the real photos and the evaluation's model points keep the full meshes.

Decimation is fast-simplification's quadric edge collapse (through trimesh, which wraps it), the
algorithm the mesh-processing tools use; vertex colours are taken from the nearest vertex of the
original mesh and normals are recomputed the engine's own way.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from poselectr.synth.objects import ObjectModel, vertex_normals
from runtime.errors import PoselectrError


def decimate(mesh: ObjectModel, max_faces: int) -> ObjectModel:
    """`mesh` with at most about `max_faces` triangles (unchanged when it has no more).

    Args:
        mesh: the object (vertices [m]).
        max_faces: the face budget (> 0).

    Returns:
        A new ObjectModel: same name, symmetries and id; fewer vertices and faces; colours of the
        nearest original vertices; recomputed normals.

    Raises:
        PoselectrError: a budget below 4 faces, or fast-simplification not installed.
    """
    if max_faces < 4:
        raise PoselectrError(f"a mesh needs at least 4 faces; got a budget of {max_faces}")
    if len(mesh.faces) <= max_faces:
        return mesh
    try:
        import fast_simplification  # noqa: F401  (trimesh's decimation calls it)
    except ImportError as e:
        raise PoselectrError("decimating meshes needs fast-simplification: pip install -e '.[train]'") from e
    import trimesh
    from scipy.spatial import cKDTree

    tm = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False)
    small = tm.simplify_quadric_decimation(face_count=int(max_faces))
    v = np.asarray(small.vertices, dtype=np.float64)
    f = np.asarray(small.faces, dtype=np.int64)
    if len(f) == 0:
        raise PoselectrError(f"decimating {mesh.name} to {max_faces} faces left nothing; raise the budget")
    _, nearest = cKDTree(np.asarray(mesh.vertices, dtype=np.float64)).query(v)
    return dataclasses.replace(mesh, vertices=v.astype(np.float32), faces=f.astype(np.int32),
                               colors=np.asarray(mesh.colors)[nearest], normals=vertex_normals(v, f))
