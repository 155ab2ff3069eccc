"""What the runtime's paint check (`runtime.paint_check`) needs of a mesh: painted surface points,
and the rotations that map the shape onto itself but that the object's declared symmetries
(its texture's) do not cover.
"""

from __future__ import annotations

import numpy as np

PAINT_POINTS = 600
SHAPE_POINTS = 3000
# a rotation is one of the shape's own when nearly all the rotated points (the 98th percentile)
# lie as near an unrotated one as the points lie to each other, times this: measured on the
# built-ins, true symmetries read 0.8-0.95 of the spacing and the nearest other rotation 2.4
SHAPE_TOLERANCE = 1.2
SPIN_STEP_DEG = 15.0
MAX_SPINS = 96


def paint_points(mesh, n: int = PAINT_POINTS, seed: int = 0) -> np.ndarray:
    """(n, 9) points evenly spread over the surface [m as the mesh's units], their face normals
    and their faces' mean vertex colour (0-255)."""
    import trimesh

    points, faces = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.float64)
    rgb = colours[np.asarray(mesh.faces)[faces]].mean(axis=1)
    return np.concatenate([points, mesh.face_normals[faces], rgb], axis=1)


def shape_spins(points: np.ndarray, continuous_only: bool = False) -> np.ndarray:
    """Rotations (M, 3, 3) about the model's axes and the shape's principal axes (through the
    model's origin), and their products, that map its surface onto itself; the identity left out.

    A turn about an axis that misses the model's origin would move the object's translation
    too: such a shape (a BOP model is centred on its box, so its axis of revolution passes the
    origin) gets none.

    Args:
        points: (N, 3) points spread evenly over the surface, model frame (the rotations turn
            about its origin) [any unit]; a few thousand.
    """
    from scipy.spatial import cKDTree

    from poselectr.symmetry import axis_angle_matrix

    tree = cKDTree(points)
    spacing = np.percentile(tree.query(points, k=2)[0][:, 1], 98)
    centred = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    axes: list[np.ndarray] = []
    for a in [*np.eye(3), *vecs.T]:
        if all(abs(float(a @ b)) < 0.999 for b in axes):
            axes.append(a)
    generators = []
    for a in axes:
        turns = [axis_angle_matrix(a, np.deg2rad(deg)) for deg in np.arange(SPIN_STEP_DEG, 360.0, SPIN_STEP_DEG)]
        own = [S for S in turns if np.percentile(tree.query(points @ S.T)[0], 98) < SHAPE_TOLERANCE * spacing]
        if not continuous_only or len(own) == len(turns):
            generators.extend(own)
    group = [np.eye(3)]
    frontier = list(generators)
    while frontier and len(group) < MAX_SPINS:
        S = frontier.pop()
        if any(np.abs(S - G).max() < 1e-3 for G in group):
            continue
        group.append(S)
        frontier.extend(S @ g for g in generators)
    return np.array(group[1:]).reshape(-1, 3, 3)


def mesh_spins(mesh, continuous_only: bool = False, seed: int = 0) -> np.ndarray:
    """`shape_spins` of a trimesh mesh's surface."""
    import trimesh

    points, _ = trimesh.sample.sample_surface_even(mesh, SHAPE_POINTS, seed=seed)
    return shape_spins(np.asarray(points), continuous_only)
