"""Translation refined by the detection box: the pose whose projected outline fills the box.

A network that reads depth from a 128-px crop sees the object's apparent size to about a pixel,
while the box a detector draws (or the visible ground-truth box) bounds the silhouette in the
full-resolution frame. Given the estimated rotation, each side of the box is one linear equation
in the translation: the outline point that is extreme along that side's axis must project onto
it (the 2D-box constraint of Mousavian et al., 2017, "3D Bounding Box Estimation Using Deep
Learning and Geometry", with the object's convex-hull points instead of its 3D box's corners).
Two caveats decide how it is used:

- A side the object does not reach (occluded there, or cut by the frame's edge) says nothing
  about the object, nor does the side of a loose box; a side more than `AGREEMENT` of the box
  from the estimate's projection, either way, is left out, as is a side on the frame's border.
  Without a full pair of opposite sides there is no scale, and the estimate is kept.
- The fit inherits the rotation's error (10-45 deg on the asymmetric built-in objects), so alone
  it is worse than the network (the shipped edge model: 62.2 -> 55.0% ADD(-S) on validation
  crops). Its errors are not the network's, though: the two are blended after the fit's
  per-object scale bias (a rasterised box is not the hull's) is divided out,
  t = (1 - weight) t + weight t_fit exp(-log_bias). Both numbers are fitted on validation
  scenes by `poselectr fit-depth` and travel in `ObjectInfo.box_fit`.

A box the tracker made from the previous pose carries no new measurement: callers refine only
with boxes that came from outside (see `Detection.tracked`).
"""

from __future__ import annotations

import numpy as np

AGREEMENT = 0.06  # a side further than this x the box's extent from the estimate's projection: not used
ITERATIONS = 4  # the extreme points settle after two or three re-linearisations
BORDER_PX = 1.0  # a side this close to the frame's edge may be cut by it


def box_edges(box: np.ndarray) -> np.ndarray:
    """(4,) pixel-edge coordinates (left, right, top, bottom) [px] of an (x, y, w, h) box of
    whole pixels whose centres sit at integer coordinates (BOP's convention)."""
    x, y, w, h = (float(v) for v in box)
    return np.array([x - 0.5, x + w - 0.5, y - 0.5, y + h - 0.5])


def projected_extent(R: np.ndarray, t: np.ndarray, points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(4,) (min u, max u, min v, max v) [px] of (M, 3) model points [m] at pose (R, t [m])."""
    X = points @ R.T + t
    u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    return np.array([u.min(), u.max(), v.min(), v.max()])


def sides_to_fit(R: np.ndarray, t: np.ndarray, points: np.ndarray, K: np.ndarray, box: np.ndarray,
                 frame_size: tuple[int, int] | None, agreement: float | None = None) -> np.ndarray:
    """(4,) bool: which sides (left, right, top, bottom) of `box` bound the object itself.

    A side more than `agreement` times the box's extent along its axis (the width for left and
    right, the height for top and bottom) from the estimate's projection is left out: inside it,
    the object is taken as occluded there; outside it, the box as loose. (One tolerance from the
    longer side let a long thin box's short pair through with its height half wrong, and that
    pair alone then set the depth.) A
    side within `BORDER_PX` of the frame's edge (`frame_size` (W, H) [px]; None: no edge check)
    may be cut by it and is left out too.
    """
    edges = box_edges(box)
    ext = projected_extent(R, t, points, K)
    a = AGREEMENT if agreement is None else agreement
    tol = a * np.array([box[2], box[2], box[3], box[3]], np.float64)
    # inside the projection: occluded there; outside it: a loose box (a hand-drawn one), which
    # would pull the object nearer
    keep = np.abs(edges - ext) < tol
    if frame_size is not None:
        W, H = frame_size
        x, y, w, h = (float(v) for v in box)
        keep &= np.array([x > BORDER_PX, x + w < W - BORDER_PX, y > BORDER_PX, y + h < H - BORDER_PX])
    return keep


def fit_translation(R: np.ndarray, t: np.ndarray, points: np.ndarray, K: np.ndarray, box: np.ndarray,
                    frame_size: tuple[int, int] | None = None,
                    agreement: float | None = None) -> np.ndarray | None:
    """The translation [m] at which `points` under `R` fill `box`'s usable sides.

    Args:
        R: (3, 3) estimated rotation, model to camera.
        t: (3,) estimated translation [m], z > 0: where the fit starts, and which sides it uses.
        points: (M, 3) outline points [m] (`ObjectInfo.outline`).
        K: (3, 3) camera matrix [px].
        box: (4,) detection box (x, y, w, h) [px].
        frame_size: (W, H) [px] of the frame, to leave out sides on its edge; None: none.
        agreement: see `sides_to_fit` (None: `AGREEMENT`).

    Returns:
        (3,) translation [m] (least squares over the usable sides; with three or fewer, the
        coordinate no side fixes stays as estimated), or None when no pair of opposite sides is
        usable, or the fit leaves the front of the camera.
    """
    R, t0 = np.asarray(R, np.float64), np.asarray(t, np.float64)
    points, K = np.asarray(points, np.float64).reshape(-1, 3), np.asarray(K, np.float64)
    keep = sides_to_fit(R, t0, points, K, box, frame_size, agreement)
    if not ((keep[0] and keep[1]) or (keep[2] and keep[3])):
        return None
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    sides = np.flatnonzero(keep)
    across = sides < 2  # left/right sides fix u, top/bottom v
    # side k: f (a + t)_axis = e_k (a + t)_z with e_k its edge from the principal point, a the
    # extreme outline point: the matrix depends on the sides only, the right side on a
    e = np.where(across, box_edges(box)[sides] - cx, box_edges(box)[sides] - cy)
    M = np.zeros((len(sides), 3))
    M[across, 0], M[~across, 1], M[:, 2] = fx, fy, -e
    free = None
    if len(sides) == 2:  # one pair fixes its axis and the depth; the other stays estimated
        free = 1 if keep[0] else 0
        M = np.vstack([M, np.eye(3)[free]])
    A = points @ R.T
    t, used = t0.copy(), None
    for _ in range(ITERATIONS):
        X = A + t
        if np.any(X[:, 2] <= 0):  # part of the object behind the camera: no projection to fit
            return None
        u, v = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
        extreme = np.array([u.argmin(), u.argmax(), v.argmin(), v.argmax()])[sides]
        if used is not None and np.array_equal(extreme, used):
            break  # the same extreme points give the same equations: converged exactly
        used = extreme
        a = A[extreme]
        b = e * a[:, 2] - np.where(across, fx * a[:, 0], fy * a[:, 1])
        if free is not None:
            b = np.append(b, t0[free])
        t = np.linalg.lstsq(M, b, rcond=None)[0]
        if not np.all(np.isfinite(t)) or t[2] <= 0:
            return None
    return t


def refine_batch(R: np.ndarray, t: np.ndarray, obj_ids: np.ndarray, K: np.ndarray,
                 boxes: np.ndarray, objects, frame_sizes: np.ndarray | None = None,
                 use: np.ndarray | None = None,
                 fit_unrefined: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Box refinement of a batch of decoded poses, as every decoder applies it.

    Args:
        R: (B, 3, 3) rotations; t: (B, 3) translations [m].
        obj_ids: (B,) BOP object ids.
        K: (B, 3, 3) or (3, 3) camera matrices [px].
        boxes: (B, 4) detection boxes (x, y, w, h) [px] the crops were cut around.
        objects: the model's `ObjectInfo`s; those with an outline and a `box_fit` are fitted
            and refined (with `fit_unrefined`, every one with an outline is fitted).
        frame_sizes: (B, 2) or (2,) (W, H) [px]; None: no frame-edge check.
        use: (B,) bool, rows to fit (default: all with a finite translation in front).
        fit_unrefined: also fit the objects without a `box_fit` (only the raw fits, which
            `poselectr fit-depth` learns from, use them; decoders skip that work).

    Returns:
        (B, 3) refined translations [m] (rows without a refinement unchanged) and (B, 3) the box
        fits before blending and bias (NaN where there is none), which `poselectr fit-depth` fits
        `box_fit` from.
    """
    t = np.asarray(t, np.float64)
    B = len(t)
    K = np.broadcast_to(np.asarray(K, np.float64), (B, 3, 3))
    sizes = None if frame_sizes is None else np.broadcast_to(np.asarray(frame_sizes), (B, 2))
    use = np.ones(B, bool) if use is None else np.asarray(use, bool)
    use = use & np.all(np.isfinite(t), axis=1) & (t[:, 2] > 0)
    by_id = {o.obj_id: o for o in objects if o.outline and (o.box_fit or fit_unrefined)}
    outlines: dict[int, np.ndarray] = {}  # converted once per call, for the objects it sees
    refined, fits = t.copy(), np.full((B, 3), np.nan)
    for i in np.flatnonzero(use):
        o = by_id.get(int(obj_ids[i]))
        if o is None:
            continue
        size = None if sizes is None else (int(sizes[i][0]), int(sizes[i][1]))
        if o.obj_id not in outlines:
            outlines[o.obj_id] = np.asarray(o.outline, np.float64)
        fit = fit_translation(R[i], t[i], outlines[o.obj_id], K[i], boxes[i], size)
        if fit is None:
            continue
        fits[i] = fit
        if o.box_fit:
            weight, log_bias = o.box_fit
            refined[i] = (1.0 - weight) * t[i] + weight * fit * np.exp(-log_bias)
    return refined, fits
