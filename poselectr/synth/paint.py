"""The built-in objects' vertex paint: smooth-noise colours and the markings that make each
shape's pose readable (a block's faces, a mug's handle side, a ring's unequal colour sectors).
Each painter takes vertex positions p (N, 3) [m] and normals n (N, 3) and returns vertex colours
(N, 3) uint8 (`finish`).
"""

from __future__ import annotations

import numpy as np


def _hex(c: str) -> np.ndarray:
    return np.array([int(c[i : i + 2], 16) for i in (1, 3, 5)], dtype=np.float64)


def smooth_noise(p: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth pseudo-random field in [-1, 1] over 3D points (sum of random sinusoids).

    A few random plane waves are enough to make a surface texture that shows rotation, with no
    texture image and no dependency on the mesh's vertex order.
    """
    rng = np.random.default_rng(seed)
    out = np.zeros(len(p))
    for _ in range(6):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        out += np.sin(p @ d * (2 * np.pi / scale) * rng.uniform(0.6, 1.6) + rng.uniform(0, 2 * np.pi))
    return out / 6 * 1.6


def mix(base: np.ndarray, other: np.ndarray, w: np.ndarray) -> np.ndarray:
    w = np.clip(w, 0.0, 1.0)[:, None]
    return base * (1 - w) + other * w


def finish(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def block(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # A different colour per face (by dominant normal) plus two stripes on +x: no rotation of the
    # box maps it onto itself.
    palette = np.array([_hex(c) for c in ("#d62828", "#f77f00", "#fcbf49", "#2a9d8f", "#3a86ff", "#8338ec")])
    axis = np.argmax(np.abs(n), axis=1)
    sign = (n[np.arange(len(n)), axis] > 0).astype(int)
    rgb = palette[axis * 2 + sign]
    stripe = (np.abs(p[:, 2] - 0.008) < 0.005) & (n[:, 0] > 0.5)
    rgb[stripe] = _hex("#ffffff")
    dot = (np.hypot(p[:, 0] - 0.02, p[:, 1] + 0.01) < 0.012) & (n[:, 2] > 0.5)
    rgb[dot] = _hex("#111111")
    return finish(rgb * (1 + 0.12 * smooth_noise(p, 0.03, 1))[:, None])


def can(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # Bands that depend on z only, so the texture keeps the continuous symmetry about z; they are
    # uneven so that top and bottom differ (no flip symmetry).
    z = p[:, 2]
    rgb = np.tile(_hex("#c1121f"), (len(p), 1))
    rgb[(z > 0.030) & (z < 0.042)] = _hex("#fdf0d5")
    rgb[(z > -0.045) & (z < -0.038)] = _hex("#003049")
    rgb[n[:, 2] > 0.9] = _hex("#b0b0b0")
    rgb[n[:, 2] < -0.9] = _hex("#505050")
    return finish(rgb * (1 + 0.08 * np.sin(z * 2 * np.pi / 0.013))[:, None])


def cone(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # Rings along z only: symmetric about z like the shape (built with its base at z = 0).
    z = p[:, 2]
    w = 0.5 + 0.5 * np.sign(np.sin(z * 2 * np.pi / 0.022))
    rgb = mix(_hex("#ffb703"), _hex("#fb5607"), w)
    rgb[n[:, 2] < -0.9] = _hex("#6a4c93")
    return finish(rgb)


def capsule(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # Four quadrant colours below, a red top and a black spiral: a half turn about any axis or a
    # quarter turn about z changes what is seen.
    x, y, z = p.T
    quad = np.array([_hex("#2b9348"), _hex("#eeeeee"), _hex("#1b4332"), _hex("#ffd166")])
    rgb = quad[(x > 0).astype(int) + 2 * (y > 0).astype(int)]
    rgb[z > 0.015] = _hex("#d62828")
    ang = np.arctan2(y, x)
    spiral = np.abs(np.sin(ang + z * 2 * np.pi / 0.05)) > 0.92
    rgb[spiral & (y > 0)] = _hex("#000000")
    return finish(rgb)


def ring(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # Three azimuth sectors of unequal width (60, 120, 180 deg) in distinct colours: neither a
    # rotation about z nor a flip maps the pattern onto itself; the top half is lighter.
    ang = np.degrees(np.arctan2(p[:, 1], p[:, 0])) % 360
    pal = np.array([_hex("#7b2cbf"), _hex("#e0aaff"), _hex("#10002b")])
    idx = np.where(ang < 60, 0, np.where(ang < 180, 1, 2))
    rgb = pal[idx]
    return finish(rgb * np.where(p[:, 2] > 0, 1.15, 0.8)[:, None])


def ell(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # Checkerboard on the long arm, plain teal on the short arm.
    x, y, z = p.T
    checker = (np.floor(x / 0.02) + np.floor(y / 0.02) + np.floor(z / 0.02)) % 2 == 0
    rgb = np.where(checker[:, None], _hex("#1d3557"), _hex("#a8dadc"))
    rgb[z > 0.019] = _hex("#06d6a0")  # the short arm
    return finish(rgb * (1 + 0.1 * smooth_noise(p, 0.04, 2))[:, None])


def mug(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # White body with a red logo on one side and a dark "coffee" top: the handle and the logo
    # fix the rotation about the mug's axis.
    x, y, z = p.T
    rgb = np.tile(_hex("#f1f1f1"), (len(p), 1))
    logo = (y < -0.03) & (np.abs(x + 0.01) < 0.018) & (np.abs(z + 0.005) < 0.022)
    rgb[logo] = _hex("#e63946")
    rgb[(n[:, 2] > 0.9) & (z > 0.045)] = _hex("#3d2314")
    rgb[x > 0.041] = _hex("#457b9d")  # the handle
    return finish(rgb * (1 + 0.05 * smooth_noise(p, 0.05, 3))[:, None])


def pyramid(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # Opposite side faces share a colour (A B A B), so the only symmetry is the 180 deg turn about
    # z, which is what models_info declares.
    side_x = np.abs(n[:, 0]) >= np.abs(n[:, 1])
    rgb = np.where(side_x[:, None], _hex("#9c6644"), _hex("#ff7b00"))
    rgb[n[:, 2] < -0.9] = _hex("#333333")
    # A band at a fixed height that is the same under (x, y) -> (-x, -y).
    band = np.abs(p[:, 2] - 0.03) < 0.004
    rgb[band] = _hex("#ffffff")
    return finish(rgb)


def dumbbell(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    # The shape turns freely about its long (x) axis, so each end and the bar carry a mark on a
    # different side: red end with a white cap toward +z, blue end with a white band toward +y,
    # a yellow strip on top of the bar; the two ends differ, so a half turn shows too.
    x, y, z = p.T
    rgb = np.tile(_hex("#8d99ae"), (len(p), 1))
    rgb[x > 0.05] = _hex("#d00000")
    rgb[x < -0.05] = _hex("#3f37c9")
    rgb[(x > 0.05) & (z > 0.012)] = _hex("#f8f9fa")
    rgb[(x < -0.05) & (y > 0.012)] = _hex("#f8f9fa")
    rgb[(np.abs(x) < 0.03) & (z > 0.005)] = _hex("#ffd60a")
    return finish(rgb)
