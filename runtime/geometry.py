"""Pose maths shared by training and deployment (numpy only).

This module is the single definition of how the network's 12 outputs become a pose, so the
trainer's targets and the runtime's decoding can never drift apart. Poses are model-to-camera,
OpenCV camera axes (x right, y down, z forward), translations in metres, pixels for image
coordinates.

Crop boxes are squares ``(cx, cy, size)`` [px]: the crop covers
``[cx - size/2, cx + size/2) x [cy - size/2, cy + size/2)`` of the frame and is resized to the
network's input side.

Translation modes:

* ``absolute``: the network regresses t [m] directly (the paper). It cannot generalize across
  crops, since a crop hides where in the frame the object was.
* ``site``: scale-invariant translation (GDR-Net's SITE, focal-normalized): the network predicts
  ``(dx, dy, dz)`` with ``dx = (u - cx) / size``, ``dy = (v - cy) / size`` for the projected
  object origin ``(u, v)``, and ``dz = t_z * size / (f * SITE_DEPTH_UNIT)`` with
  ``f = (fx + fy) / 2``. ``t_z * size / f`` is close to the object's metric extent whatever its
  distance; dividing by a fixed 0.1 m makes dz of order 1, like the rotation entries, so the
  paper's unweighted L2 loss does not starve the depth (the term ADD is most sensitive to).
  Decoding needs the camera matrix and the box, which the runtime knows and the graph never does.
"""

from __future__ import annotations

import numpy as np

TRANSLATION_MODES = ("site", "absolute")
ROTATION_MODES = ("allocentric", "egocentric")
SITE_DEPTH_UNIT = 0.1  # [m]


def ray_rotation(t: np.ndarray) -> np.ndarray:
    """The rotation taking the optical axis (0, 0, 1) onto the ray through `t`, about their
    common perpendicular (the smallest such rotation).

    Args:
        t: (..., 3) points in front of the camera [m].

    Returns:
        (..., 3, 3) rotations.
    """
    t = np.asarray(t, dtype=np.float64)
    d = t / np.linalg.norm(t, axis=-1, keepdims=True)
    vx, vy, c = -d[..., 1], d[..., 0], d[..., 2]  # v = z x d, |v| = sin, c = cos
    # Rodrigues, R = I + [v]x + [v]x^2 / (1 + c) = c I + [v]x + v v^T / (1 + c), written entry by
    # entry: at batch 1 each numpy call's fixed cost is the time (2.3x faster than building [v]x)
    f = 1.0 / (1.0 + c)
    R = np.empty(d.shape[:-1] + (3, 3))
    R[..., 0, 0] = c + f * vx * vx
    R[..., 0, 1] = R[..., 1, 0] = f * vx * vy
    R[..., 0, 2] = vy
    R[..., 1, 1] = c + f * vy * vy
    R[..., 1, 2] = -vx
    R[..., 2, 0] = -vy
    R[..., 2, 1] = vx
    R[..., 2, 2] = c
    return R


def encode_rotation(R: np.ndarray, t: np.ndarray, mode: str = "allocentric") -> np.ndarray:
    """Rotation [model -> camera] -> the rotation the network regresses.

    ``allocentric`` (GDR-Net, 3D-RCNN): the rotation as seen along the ray to the object,
    ``ray_rotation(t)^T R``. A crop shows the object from that ray, whatever the crop's place in
    the frame: the egocentric R of the same crop differs by up to the ray's angle (~30 deg at the
    border of a 640x480 LINEMOD frame), which the network cannot see. ``egocentric``: R itself
    (the paper; models exported before this mode existed).

    Args:
        R: (..., 3, 3) rotations; t: (..., 3) translations [m].
    """
    if mode == "egocentric":
        return np.asarray(R, dtype=np.float64).copy()
    _check_rotation(mode)
    return np.swapaxes(ray_rotation(t), -1, -2) @ np.asarray(R, dtype=np.float64)


def decode_rotation(R_net: np.ndarray, t: np.ndarray, mode: str = "allocentric") -> np.ndarray:
    """Inverse of `encode_rotation`: (..., 3, 3) rotations, t (..., 3) [m] (decoded)."""
    if mode == "egocentric":
        return np.asarray(R_net, dtype=np.float64).copy()
    _check_rotation(mode)
    return ray_rotation(t) @ np.asarray(R_net, dtype=np.float64)


def _check_rotation(mode: str) -> None:
    if mode not in ROTATION_MODES:
        raise ValueError(f"unknown rotation mode {mode!r}; choose one of {ROTATION_MODES}")


def project_to_so3(m: np.ndarray) -> np.ndarray:
    """Nearest rotation to each 3x3 matrix (SVD, determinant fixed to +1).

    Args:
        m: (..., 3, 3) or (..., 9) matrices, row-major when flat.

    Returns:
        (..., 3, 3) rotations, float64, orthonormal with det +1.
    """
    m = np.asarray(m, dtype=np.float64)
    if m.shape[-1] == 9:
        m = m.reshape(*m.shape[:-1], 3, 3)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"expected (..., 3, 3) or (..., 9) matrices, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("rotation output contains NaN or inf; the model output is not a pose")
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    # a reflection: flip the least singular direction, u diag(1, 1, -1) vt = r - 2 u_3 v_3^T
    neg = np.linalg.det(r) < 0
    if np.any(neg):
        r[neg] -= 2.0 * u[neg][..., :, 2:] * vt[neg][..., 2:, :]
    return r


def focal(K: np.ndarray) -> np.ndarray:
    """Mean focal length [px] of (..., 3, 3) camera matrices -> (...)."""
    K = np.asarray(K, dtype=np.float64)
    return 0.5 * (K[..., 0, 0] + K[..., 1, 1])


def encode_translation(
    t: np.ndarray, K: np.ndarray, box: np.ndarray, mode: str = "site"
) -> np.ndarray:
    """Translation [m] -> the network's 3 translation targets.

    Args:
        t: (..., 3) translation [m].
        K: (..., 3, 3) camera matrix [px].
        box: (..., 3) square crop box (cx, cy, size) [px].
        mode: "site" or "absolute".

    Returns:
        (..., 3) targets: (dx, dy, dz), unitless, for "site"; t itself for "absolute".
    """
    t = np.asarray(t, dtype=np.float64)
    if mode == "absolute":
        return t.copy()
    _check_mode(mode)
    K = np.asarray(K, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    z = t[..., 2]
    u = K[..., 0, 0] * t[..., 0] / z + K[..., 0, 2]
    v = K[..., 1, 1] * t[..., 1] / z + K[..., 1, 2]
    size = box[..., 2]
    return np.stack(
        [(u - box[..., 0]) / size, (v - box[..., 1]) / size, z * size / (focal(K) * SITE_DEPTH_UNIT)], axis=-1
    )


def decode_translation(
    code: np.ndarray, K: np.ndarray, box: np.ndarray, mode: str = "site"
) -> np.ndarray:
    """The network's 3 translation outputs -> translation [m]; inverse of `encode_translation`.

    Args:
        code: (..., 3) network translation outputs.
        K: (..., 3, 3) camera matrix [px].
        box: (..., 3) square crop box (cx, cy, size) [px].
        mode: "site" or "absolute".

    Returns:
        (..., 3) translation [m].
    """
    code = np.asarray(code, dtype=np.float64)
    if mode == "absolute":
        return code.copy()
    _check_mode(mode)
    K = np.asarray(K, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    size = box[..., 2]
    z = code[..., 2] * focal(K) * SITE_DEPTH_UNIT / size
    u = box[..., 0] + code[..., 0] * size
    v = box[..., 1] + code[..., 1] * size
    x = (u - K[..., 0, 2]) * z / K[..., 0, 0]
    y = (v - K[..., 1, 2]) * z / K[..., 1, 1]
    return np.stack([x, y, z], axis=-1)


def decode_pose(
    out: np.ndarray, K: np.ndarray, box: np.ndarray, mode: str = "site",
    rotation: str = "egocentric", depth_correction: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Network output 12-vectors -> (R, t).

    Args:
        out: (B, 12) raw outputs: 9 rotation entries (row-major) then 3 translation codes.
        K: (B, 3, 3) or (3, 3) camera matrix [px].
        box: (B, 3) square crop boxes (cx, cy, size) [px].
        mode: translation mode of the model.
        rotation: rotation mode of the model (allocentric rotations turn along the ray through
            the decoded translation).
        depth_correction: (B, 2) `correct_depth` coefficients per row (the objects'
            `ObjectInfo.depth_correction`, `runtime.metadata.depth_coefficients`); None: none.

    Returns:
        R: (B, 3, 3) rotations; t: (B, 3) translations [m].
    """
    out = np.asarray(out, dtype=np.float64)
    if out.ndim != 2 or out.shape[1] != 12:
        raise ValueError(f"expected (B, 12) pose outputs, got shape {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError("model output contains NaN or inf; refusing to return it as a pose")
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (out.shape[0], 3, 3))
    t = decode_translation(out[:, 9:], K, box, mode)
    R = project_to_so3(out[:, :9])
    ok = t[:, 2] > 0  # behind the camera there is no ray to turn along; the runtime flags those
    if depth_correction is not None:
        t[ok] = correct_depth(t[ok], np.asarray(depth_correction, dtype=np.float64).reshape(-1, 2)[ok])
    if rotation != "egocentric":
        R[ok] = decode_rotation(R[ok], t[ok], rotation)
    return R, t


def correct_depth(t: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Translations moved along their rays by a fitted off-axis depth correction.

    A model that reads depth from a crop alone is biased by the ray's angle (perspective
    stretches an off-axis object radially; see `crop_geometry`). `poselectr fit-depth` fits, per
    object, log(z_est / z_true) ~= c0 + c1 * |r|^2 with r = (x/z, y/z) of the estimate, and this
    divides it out. Scaling along the ray keeps the projected centre (the projected size scales by
    the inverse), so the pose stays on the object the crop saw.

    Args:
        t: (B, 3) translations [m], z > 0.
        coefficients: (B, 2) (c0, c1) per row (unitless); zeros leave a row as it is.

    Returns:
        (B, 3) corrected translations [m].
    """
    t = np.asarray(t, dtype=np.float64)
    c = np.asarray(coefficients, dtype=np.float64).reshape(-1, 2)
    scale = np.ones(len(t))
    on = np.any(c != 0, axis=1)  # rows without a correction stay bit for bit, however extreme
    with np.errstate(all="ignore"):  # a ray at z ~ 0 overflows: the decoder flags that pose
        r2 = (t[on, 0] / t[on, 2]) ** 2 + (t[on, 1] / t[on, 2]) ** 2
        scale[on] = np.exp(-(c[on, 0] + c[on, 1] * r2))
    return t * scale[:, None]


def project_points(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project model points into the image.

    Args:
        points: (N, 3) model points [m].
        R: (3, 3) rotation; t: (3,) translation [m]; K: (3, 3) camera matrix [px].

    Returns:
        (N, 2) pixel coordinates.
    """
    cam = np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def crop_geometry(K: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Where a crop sits in its frame, for models that read it (`ModelConfig.crop_geometry`).

    A crop alone hides its place in the frame, and off the optical axis perspective stretches
    the object radially by up to 1/cos of the ray's angle (10% at 25 deg): the same crop is a
    nearer or a farther object depending on where it was cut. CLIFF (Li et al., ECCV 2022) feeds
    the box's place and scale to the regressor for this reason.

    Args:
        K: (..., 3, 3) camera matrices [px].
        box: (..., 3) square crop boxes (cx, cy, size) [px].

    Returns:
        (..., 3) float32: the ray through the box centre as (x/z, y/z), and size / f (unitless).
    """
    K = np.asarray(K, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    return np.stack([(box[..., 0] - K[..., 0, 2]) / K[..., 0, 0], (box[..., 1] - K[..., 1, 2]) / K[..., 1, 1],
                     box[..., 2] / focal(K)], axis=-1).astype(np.float32)


def plausible_crop_geometry(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 `crop_geometry` rows of plausible boxes (rays within +-0.4, sizes 0.05-0.45
    of f): the stand-in where a model that reads the crop geometry runs without real boxes
    (export checks, benchmark inputs and calibration without a dataset)."""
    u = np.random.default_rng(seed).uniform(0.0, 1.0, (n, 3))
    return np.stack([0.8 * u[:, 0] - 0.4, 0.8 * u[:, 1] - 0.4, 0.05 + 0.4 * u[:, 2]], axis=1).astype(np.float32)


def square_box(x: float, y: float, w: float, h: float, scale: float = 1.0) -> np.ndarray:
    """Square crop box (cx, cy, size) [px] around an axis-aligned box (x, y, w, h) [px]."""
    return np.array([x + 0.5 * w, y + 0.5 * h, max(w, h) * scale], dtype=np.float64)


def crop_matrix(box: np.ndarray, out_size: int, angle: float = 0.0) -> np.ndarray:
    """2x3 affine map from frame pixels to crop pixels for `cv2.warpAffine`.

    Args:
        box: (3,) square box (cx, cy, size) [px].
        out_size: side of the output crop [px].
        angle: turn of the crop's content about its centre [rad], x towards y in pixel
            coordinates (clockwise on screen): a pixel at offset d from the box centre lands at
            rot(angle) d from the crop centre. 0: the plain crop training uses.
    """
    cx, cy, size = (float(v) for v in box)
    if not size > 0:
        raise ValueError(f"crop box size must be positive, got {size}")
    s = out_size / size
    if angle == 0.0:
        return np.array([[s, 0.0, -s * (cx - 0.5 * size)], [0.0, s, -s * (cy - 0.5 * size)]])
    c, n = s * np.cos(angle), s * np.sin(angle)
    A = np.array([[c, -n], [n, c]])
    return np.hstack([A, (0.5 * out_size - A @ np.array([cx, cy]))[:, None]])


def rotation_about_ray(K: np.ndarray, uv: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Camera-frame rotations by `angle` [rad] about the rays through pixels `uv`.

    Turning a crop's content by `angle` about its centre (`crop_matrix`) shows the network what
    a camera rolled about the ray through that centre would see, up to the perspective of an
    off-axis crop: a pose read off the turned crop is this rotation times the frame's pose.

    Args:
        K: (3, 3) or (N, 3, 3) camera matrices [px]; uv: (N, 2) pixels [px]; angle: scalar or
            (N,) [rad].

    Returns:
        (N, 3, 3) rotations (Rodrigues' formula about the unit rays).
    """
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    d = (np.linalg.inv(np.asarray(K, np.float64)) @ np.c_[uv, np.ones(len(uv))][..., None])[..., 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    z = np.zeros(len(d))
    W = np.stack([z, -d[:, 2], d[:, 1], d[:, 2], z, -d[:, 0], -d[:, 1], d[:, 0], z], axis=1).reshape(-1, 3, 3)
    a = np.broadcast_to(np.asarray(angle, np.float64), (len(d),))[:, None, None]
    return np.eye(3) + np.sin(a) * W + (1.0 - np.cos(a)) * (W @ W)


def _check_mode(mode: str) -> None:
    if mode not in TRANSLATION_MODES:
        raise ValueError(f"unknown translation mode {mode!r}; choose one of {TRANSLATION_MODES}")
