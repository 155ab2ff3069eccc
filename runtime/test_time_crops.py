"""Test-time crops: several crops of one detection, their poses averaged into one.

Where a box happens to cut, and at which sub-cell phase of the feature grid the object sits,
moves the network's estimate a little; crops shifted by a few percent of the box see the same
object at other phases, and their mean pose is better than any one of them (the edge model, 5
crops: +2.6 points of ADD(-S) 0.1d on the validation gate crops, +2.4 on the test split,
docs/RESULTS.md). Crops turned by right angles about their centre show the network the object
as a camera rolled about the crop's ray would see it: views as far apart as the network's
rotation errors allow, each pose turned back (`unturn`) before the mean; no pixel is
interpolated twice or cut off by the turn, and they gain more than the shifts, on tracked boxes
too; they are only for models trained on every camera roll (`check_turns`). The shifts pay
through the box refinement, which turns the averaged rotation into a better depth, so boxes the
tracker made (which it does not refine by) gain little from them. It costs one inference per
crop, so it is an option (`--test-time-crops N`), not the default.

The crops of detection b are rows b * N .. b * N + N - 1 of a batch, the nominal crop first,
so the decoders can take the nominal crop's square and image for what follows the average (the
box refinement, the paint check).
"""

from __future__ import annotations

import numpy as np

from runtime.arg_types import TEST_TIME_CROPS
from runtime.errors import PoselectrError
from runtime.geometry import project_to_so3, rotation_about_ray

# (x, y shift of the square's centre [fraction of its side], turn of its content [deg]) of
# each crop, the nominal crop first; patterns fixed before they were scored (the shifts by
# benchmarks/test_time_crops.py, the turns by benchmarks/turned_crops.py; docs/RESULTS.md)
_SHIFTS = ((0.06, 0.06, 0.0), (-0.06, -0.06, 0.0), (0.06, -0.06, 0.0), (-0.06, 0.06, 0.0))
_TURNS = ((0.0, 0.0, 90.0), (0.0, 0.0, 180.0), (0.0, 0.0, -90.0))
NOMINAL = (0.0, 0.0, 0.0)
PATTERNS: dict[int, tuple[tuple[float, float, float], ...]] = {
    1: (NOMINAL,),
    4: (NOMINAL, *_TURNS),  # the box turned by 0, 90, 180 and 270 deg
    5: (NOMINAL, *_SHIFTS),  # the box and its four diagonal shifts
}
CHOICES = TEST_TIME_CROPS
assert CHOICES == tuple(sorted(PATTERNS)) and all(len(v) == k for k, v in PATTERNS.items())


def check_count(n: int) -> int:
    """`n` if it is a number of test-time crops the decoders support; a `PoselectrError` naming
    the choices otherwise."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n not in CHOICES:
        raise PoselectrError(f"test-time crops (--test-time-crops) must be one of "
                             f"{', '.join(map(str, CHOICES))}, got {n!r}")
    return int(n)


def check_turns(n: int, camera_roll: tuple[float, float] | None, model: str = "the model") -> int:
    """`n` if its pattern's turned crops show `model` views it was trained on: a model trained
    on every camera roll (`camera_roll` (-180, 180) [deg], recorded at training and carried
    by the checkpoint and the exported file); a one-line `PoselectrError` otherwise.

    A model trained on upright views (LM-O's: the camera rolled +-30 deg) has never seen an
    object upside down: on validation the LM-O model read 48.8% with five shifted crops and
    14.2% with the four turned ones.
    """
    n = check_count(n)
    turns = np.abs(crop_angles(n))
    if not turns.any():
        return n
    lo, hi = camera_roll if camera_roll is not None else (None, None)
    if lo is not None and lo <= -180.0 + ROLL_SLACK and hi >= 180.0 - ROLL_SLACK:
        return n
    seen = ("does not record the camera rolls it was trained on" if lo is None
            else f"was trained on camera rolls of {lo:g} .. {hi:g} deg only")
    raise PoselectrError(f"--test-time-crops {n} turns crops by up to {np.degrees(turns.max()):g} deg, but "
                         f"{model} {seen}: turned crops would show it views it has never seen; use "
                         "--test-time-crops 5 (shifted crops), or a model trained on every roll (renders "
                         "with uniform rotations, as `poselectr synth --preset benchmark` draws them)")


# a roll range this close to the full circle counts as all of it [deg]
ROLL_SLACK = 1.0


def shifted_squares(squares: np.ndarray, n: int) -> np.ndarray:
    """(B * n, 3) square boxes (cx, cy, side) [px]: each of `squares` (B, 3) followed by the
    other n - 1 squares of its pattern (`PATTERNS[n]`; a turned crop keeps its box)."""
    squares = np.asarray(squares, np.float64).reshape(-1, 3)
    shifts = np.asarray(PATTERNS[check_count(n)], np.float64)[:, :2]  # (n, 2)
    out = np.repeat(squares[:, None, :], n, axis=1)  # (B, n, 3)
    out[..., :2] += shifts[None] * squares[:, None, 2:3]
    return out.reshape(-1, 3)


def crop_angles(n: int) -> np.ndarray:
    """(n,) turns [rad] of the crops of one box under `PATTERNS[n]`, for `crop_matrix`."""
    return np.deg2rad(np.asarray(PATTERNS[check_count(n)], np.float64)[:, 2])


def unturn(R: np.ndarray, t: np.ndarray, K: np.ndarray, squares: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The poses read off turned crops, turned back into the frame's camera.

    A crop whose content is turned by a about its centre shows what a camera rolled by a about
    the ray through that centre sees (`geometry.rotation_about_ray`, Q): the pose decoded from
    it is Q times the frame's, so the frame's is Q^T times it, rotation and translation alike.
    Rows of the nominal and shifted crops pass unchanged; rows that are not poses stay NaN.

    Args:
        R: (B * n, 3, 3) decoded rotations; t: (B * n, 3) decoded translations [m].
        K: (3, 3) or (B * n, 3, 3) camera matrices [px]; squares: (B * n, 3) (cx, cy, side) [px].
        n: crops per box (`PATTERNS[n]`).

    Returns:
        (B * n, 3, 3) rotations and (B * n, 3) translations [m] in the frame's camera.
    """
    R = np.array(R, np.float64).reshape(-1, 3, 3)
    t = np.array(t, np.float64).reshape(-1, 3)
    angles = np.tile(crop_angles(n), len(R) // n)
    turned = np.flatnonzero(angles != 0.0)
    if len(turned):
        K = np.asarray(K, np.float64)
        K = K[turned] if K.ndim == 3 else K
        Qt = np.swapaxes(rotation_about_ray(K, np.asarray(squares, np.float64).reshape(-1, 3)[turned, :2],
                                            angles[turned]), 1, 2)
        R[turned] = Qt @ R[turned]
        t[turned] = (Qt @ t[turned][..., None])[..., 0]
    return R, t


def combine_poses(R: np.ndarray, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean poses of groups of n consecutive rows.

    Rotations: the chordal mean (the rotation nearest the sum of the matrices); translations:
    the mean ray (x/z, y/z) at the geometric-mean depth, so a far outlier weighs no more than a
    near one. Rows that are not poses (NaN, or behind the camera) are left out of their group; a
    group with none gives NaN.

    Args:
        R: (B * n, 3, 3) rotations; t: (B * n, 3) translations [m].

    Returns:
        (B, 3, 3) rotations and (B, 3) translations [m].
    """
    R = np.asarray(R, np.float64).reshape(-1, n, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, n, 3)
    ok = np.all(np.isfinite(R), axis=(2, 3)) & np.all(np.isfinite(t), axis=2)
    with np.errstate(invalid="ignore"):
        ok &= t[..., 2] > 0
    B = len(R)
    R_out, t_out = np.full((B, 3, 3), np.nan), np.full((B, 3), np.nan)
    for b in np.flatnonzero(ok.any(axis=1)):
        Rs, ts = R[b, ok[b]], t[b, ok[b]]
        R_out[b] = project_to_so3(Rs.sum(axis=0))
        z = np.exp(np.log(ts[:, 2]).mean())
        ray = (ts[:, :2] / ts[:, 2:3]).mean(axis=0)
        t_out[b] = (ray[0] * z, ray[1] * z, z)
    return R_out, t_out
