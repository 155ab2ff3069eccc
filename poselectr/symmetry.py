"""BOP symmetry annotations -> the finite set of transforms a symmetric object looks the same under.

As bop_toolkit's `misc.get_symmetry_transformations`: every discrete symmetry, every step of each
continuous one (rotations about its axis through its offset), and their products, identity first.
"""

from __future__ import annotations

import math

import numpy as np


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by `angle` [rad] about the unit vector `axis` (3,) -> (3, 3) (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def symmetry_transforms(
    continuous: tuple | list = (), discrete: tuple | list = (), continuous_steps: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """The object's symmetry transforms x -> R_s x + t_s (model frame).

    Args:
        continuous: (axis (3,), offset (3,) [m]) pairs: the object is unchanged by any rotation
            about `axis` through the point `offset`.
        discrete: (4, 4) transforms, translation part [m].
        continuous_steps: rotations each continuous symmetry is discretised into (bop_toolkit
            derives its count from a maximum step; a fixed count keeps batches rectangular).

    Returns:
        R: (S, 3, 3) rotations and t: (S, 3) translations [m], S >= 1, the identity first.
    """
    disc = [(np.eye(3), np.zeros(3))]
    for m in discrete:
        m = np.asarray(m, dtype=np.float64)
        disc.append((m[:3, :3], m[:3, 3]))
    cont = [(np.eye(3), np.zeros(3))]
    for axis, offset in continuous:
        offset = np.asarray(offset, dtype=np.float64)
        steps = []
        for i in range(continuous_steps):
            R = axis_angle_matrix(axis, 2.0 * math.pi * i / continuous_steps)
            steps.append((R, offset - R @ offset))  # rotate about the axis through `offset`
        cont = [(Rs @ Rc, Rs @ tc + ts) for Rs, ts in steps for Rc, tc in cont]
    out = [(Rc @ Rd, Rc @ td + tc) for Rd, td in disc for Rc, tc in cont]
    return np.stack([r for r, _ in out]), np.stack([t for _, t in out])
