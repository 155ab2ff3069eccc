"""Random scene content for the synthetic engine: poses, occluders, lights and backgrounds.

Everything here is numpy drawn from one `np.random.Generator` per image, so an image depends only
on (seed, split, scene, image) and not on which worker rendered it or in what order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from poselectr.synth.render import OCCLUDER_ID, Light, Placement
from runtime.errors import PoselectrError

# Each split draws from its own seed stream, so held-out test images never repeat training ones.
SPLIT_STREAMS = {"train": 0, "test": 1}


def image_rng(seed: int, split: str, scene_id: int, im_id: int) -> np.random.Generator:
    """The generator for one image; independent of worker count and order."""
    stream = SPLIT_STREAMS.get(split)
    if stream is None:
        stream = 1000 + sum(ord(c) * 31**i for i, c in enumerate(split)) % 1_000_000
    return np.random.default_rng(np.random.SeedSequence([int(seed), stream, int(scene_id), int(im_id)]))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly from SO(3) (normalized Gaussian quaternion) -> (3, 3)."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class SceneParams:
    """How scenes are drawn.

    Attributes:
        depth_range: (near, far) object distance along the optical axis [m].
        margin: fraction of the frame kept free at each border for the projected object origin.
        occluder_prob: chance that an annotated object gets an occluder in front of it.
        separation: minimum distance between projected object origins, as a fraction of the sum
            of their projected radii (keeps several objects per image mostly visible).
        view: "uniform" (rotations uniform on SO(3)) or "upright" (the camera looks at the
            object from `elevation_range` above its x-y plane, as at objects standing on a
            table: LINEMOD's and LM-O's models have +z up).
        elevation_range: (lo, hi) camera elevation above the object's x-y plane [deg] ("upright").
        roll_range: (lo, hi) in-plane rotation of the camera about its axis [deg] ("upright").
        tint_jitter: per-object vertex-colour gain drawn from [1 - j, 1 + j] per channel.
        specular: (lo, hi) strength of a white Blinn-Phong highlight (0 keeps Lambert only).
        photo_backgrounds: chance that a background is a photograph (scikit-image's bundled
            photos, cropped, flipped and colour-jittered) instead of a procedural one.
        sensor: frame-level camera effects: white balance, sensor noise, blur, JPEG artefacts.
    """

    depth_range: tuple[float, float] = (0.35, 0.9)
    margin: float = 0.04
    occluder_prob: float = 0.3
    separation: float = 0.7
    view: str = "uniform"
    elevation_range: tuple[float, float] = (-14.0, 89.0)
    roll_range: tuple[float, float] = (-30.0, 30.0)
    tint_jitter: float = 0.1
    specular: tuple[float, float] = (0.0, 0.0)
    photo_backgrounds: float = 0.0
    sensor: bool = False


@dataclass
class SceneSpec:
    """One drawn scene: what the renderer needs and the annotation it implies.

    Attributes:
        objects: annotated placements; `objects[k]` is GT index k and has instance id k + 1.
        occluders: distractor placements (instance id `OCCLUDER_ID`).
        light: the light.
    """

    objects: list[Placement]
    occluders: list[Placement] = field(default_factory=list)
    light: Light = Light()

    @property
    def placements(self) -> list[Placement]:
        return [*self.objects, *self.occluders]

    @property
    def ids(self) -> list[int]:
        return [k + 1 for k in range(len(self.objects))] + [OCCLUDER_ID] * len(self.occluders)


def upright_rotation(rng: np.random.Generator, t: np.ndarray, params: SceneParams) -> np.ndarray:
    """A model-to-camera rotation seen from above the object's x-y plane -> (3, 3).

    The camera sits at an elevation drawn from `params.elevation_range` and any azimuth, looks
    at the object's origin with the model's +z up in the image, then rolls about its axis by
    `params.roll_range`. That view is the allocentric one (object on the optical axis); the ray
    rotation to `t` turns it into the egocentric pose, so the object looks the same wherever it
    sits in the frame.

    Args:
        rng: the image's generator.
        t: (3,) object translation [m] (only its direction is used).
        params: the scene distribution.
    """
    elev = np.radians(rng.uniform(*params.elevation_range))
    azim = rng.uniform(0.0, 2.0 * np.pi)
    roll = np.radians(rng.uniform(*params.roll_range))
    elev = float(np.clip(elev, -np.radians(89.5), np.radians(89.5)))  # look-at is singular at the pole
    to_cam = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    zc = -to_cam
    up = np.array([0.0, 0.0, 1.0])
    yc = -(up - up.dot(zc) * zc)
    yc /= np.linalg.norm(yc)
    xc = np.cross(yc, zc)
    allo = np.stack([xc, yc, zc])  # rows: camera axes in model coordinates
    c, s = np.cos(roll), np.sin(roll)
    allo = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ allo
    return ray_rotation(t) @ allo


def ray_rotation(t: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the optical axis (0, 0, 1) onto the ray through t -> (3, 3)."""
    d = np.asarray(t, dtype=np.float64) / np.linalg.norm(t)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s, c = np.linalg.norm(axis), d[2]
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def sample_light(rng: np.random.Generator, specular: tuple[float, float] = (0.0, 0.0)) -> Light:
    """A random light coming from the camera's side of the scene (Lambert, plus a highlight
    of strength drawn from `specular` when its upper end is above 0)."""
    d = rng.normal(size=3)
    d[2] = -abs(d[2]) - 0.3  # toward the camera (negative z), so lit faces are seen
    d /= np.linalg.norm(d)
    tint = rng.uniform(0.85, 1.15, size=3)
    diffuse = rng.uniform(0.45, 1.1) * tint
    ambient = rng.uniform(0.15, 0.5) * rng.uniform(0.9, 1.1, size=3)
    if specular[1] <= 0:  # no draw at all: datasets made before highlights existed stay identical
        return Light(tuple(d), tuple(diffuse), tuple(ambient))
    return Light(tuple(d), tuple(diffuse), tuple(ambient), specular=float(rng.uniform(*specular)),
                 shininess=float(rng.uniform(8.0, 64.0)))


def sample_scene(
    rng: np.random.Generator,
    object_indices: list[int],
    diameters: list[float],
    K: np.ndarray,
    width: int,
    height: int,
    params: SceneParams,
    n_occluder_meshes: int,
    occluder_mesh_offset: int,
) -> SceneSpec:
    """Draw poses for the given objects, occluders and a light.

    Args:
        rng: the image's generator.
        object_indices: mesh index of each object to place (the GT order).
        diameters: diameter [m] of every object mesh, indexed like the meshes.
        K: (3, 3) camera matrix [px].
        width, height: image size [px].
        params: the scene distribution.
        n_occluder_meshes: how many occluder meshes exist (0 disables occluders).
        occluder_mesh_offset: mesh index of the first occluder mesh.
    """
    K = np.asarray(K, dtype=np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    Kinv = np.linalg.inv(K)
    lo, hi = params.depth_range
    mx, my = params.margin * width, params.margin * height
    placed: list[tuple[float, float, float]] = []  # (u, v, projected radius)
    objects = []
    for idx in object_indices:
        radius = 0.5 * diameters[idx]
        for _ in range(30):  # rejection sampling of a free spot; accept the last try otherwise
            z = rng.uniform(lo, hi)
            u, v = rng.uniform(mx, width - mx), rng.uniform(my, height - my)
            r = f * radius / z
            if all(np.hypot(u - pu, v - pv) >= params.separation * (r + pr) for pu, pv, pr in placed):
                break
        placed.append((u, v, r))
        t = z * (Kinv @ np.array([u, v, 1.0]))
        R = upright_rotation(rng, t, params) if params.view == "upright" else random_rotation(rng)
        objects.append(Placement(idx, R, t))
    occluders = []
    if n_occluder_meshes > 0:
        for obj, (u, v, r) in zip(objects, placed):
            if rng.random() >= params.occluder_prob:
                continue
            z_obj = float(obj.t[2])
            z = max(z_obj - rng.uniform(0.06, 0.2), 0.2)
            ang = rng.uniform(0, 2 * np.pi)
            dist = r * rng.uniform(0.5, 1.3)
            uo, vo = u + dist * np.cos(ang), v + dist * np.sin(ang)
            # The occluder meshes are about 1 m across: scale them to a fraction of the object's
            # apparent size at the occluder's depth.
            scale = rng.uniform(0.3, 0.8) * diameters[obj.mesh] * z / z_obj
            tint = tuple(rng.uniform(0.35, 1.25, size=3))
            occluders.append(
                Placement(
                    occluder_mesh_offset + int(rng.integers(n_occluder_meshes)),
                    random_rotation(rng),
                    z * (Kinv @ np.array([uo, vo, 1.0])),
                    scale=float(scale),
                    tint=tint,
                )
            )
    light = sample_light(rng, params.specular)
    tint = tuple(rng.uniform(1.0 - params.tint_jitter, 1.0 + params.tint_jitter, size=3))
    objects = [Placement(o.mesh, o.R, o.t, o.scale, tint) for o in objects]
    return SceneSpec(objects=objects, occluders=occluders, light=light)


# ------------------------------------------------------------------------------- backgrounds

_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates normalized by the larger side, cached per size (float32)."""
    key = (width, height)
    if key not in _GRIDS:
        s = float(max(width, height))
        x = (np.arange(width, dtype=np.float32) / s)[None, :]
        y = (np.arange(height, dtype=np.float32) / s)[:, None]
        _GRIDS[key] = (np.broadcast_to(x, (height, width)), np.broadcast_to(y, (height, width)))
    return _GRIDS[key]


def _colors(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(0, 255, size=(n, 3)).astype(np.float32)


def _bg_noise(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    # Value noise: a few octaves of random low-resolution grids upsampled smoothly.
    out = np.zeros((h, w, 3), np.float32)
    total = 0.0
    for cells, amp in ((4, 1.0), (10, 0.5), (28, 0.25), (80, 0.12)):
        g = rng.random((max(2, cells * h // w), cells, 3)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
    out = np.clip(out / total, 0, 1)
    if rng.random() < 0.5:  # two-colour version: map the noise through a random ramp
        a, b = _colors(rng, 2)
        m = out.mean(axis=2, keepdims=True)
        m = (m - m.min()) / max(float(np.ptp(m)), 1e-6)
        return a * (1 - m) + b * m
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6) * 255.0


def _bg_gradient(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    x, y = _grid(w, h)
    ang = rng.uniform(0, 2 * np.pi)
    s = np.cos(ang) * x + np.sin(ang) * y
    s = (s - s.min()) / max(float(np.ptp(s)), 1e-6)
    a, b, c = _colors(rng, 3)
    s3 = s[..., None]
    if rng.random() < 0.5:
        return a * (1 - s3) + b * s3
    # Three stops: a -> b -> c.
    return np.where(s3 < 0.5, a + (b - a) * (2 * s3), b + (c - b) * (2 * s3 - 1))


def _bg_stripes(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    x, y = _grid(w, h)
    ang = rng.uniform(0, np.pi)
    freq = rng.uniform(3, 40)
    u = np.cos(ang) * x + np.sin(ang) * y
    a, b = _colors(rng, 2)
    if rng.random() < 0.5:  # checkerboard
        vv = -np.sin(ang) * x + np.cos(ang) * y
        m = (np.sin(2 * np.pi * freq * u) * np.sin(2 * np.pi * freq * vv) > 0).astype(np.float32)
    elif rng.random() < 0.5:  # hard stripes
        m = (np.sin(2 * np.pi * freq * u) > rng.uniform(-0.5, 0.5)).astype(np.float32)
    else:  # soft stripes
        m = 0.5 + 0.5 * np.sin(2 * np.pi * freq * u)
    m3 = m[..., None]
    return a * (1 - m3) + b * m3


def _bg_blobs(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    img = np.empty((h, w, 3), np.float32)
    img[:] = _colors(rng, 1)[0]
    for _ in range(int(rng.integers(5, 30))):
        center = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(w // 40 + 1, w // 4)), int(rng.integers(h // 40 + 1, h // 4)))
        cv2.ellipse(img, center, axes, float(rng.uniform(0, 180)), 0, 360, _colors(rng, 1)[0].tolist(), -1)
    sigma = float(rng.uniform(1.0, 0.03 * max(w, h)))
    return cv2.GaussianBlur(img, (0, 0), sigma)


BACKGROUNDS = {"noise": _bg_noise, "gradient": _bg_gradient, "stripes": _bg_stripes, "blobs": _bg_blobs}


_PHOTOS: list[np.ndarray] = []
PHOTO_NAMES = ("astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "grass", "gravel", "moon",
               "coins", "hubble_deep_field", "immunohistochemistry", "retina", "clock", "page", "text")


def _photos() -> list[np.ndarray]:
    """scikit-image's bundled photographs as (h, w, 3) uint8 RGB (loaded once per process)."""
    if not _PHOTOS:
        try:
            import skimage.data
        except ImportError as e:
            raise PoselectrError("photo backgrounds need scikit-image: pip install 'poselectr[train]'") from e
        for name in PHOTO_NAMES:
            im = np.asarray(getattr(skimage.data, name)())
            im = np.repeat(im[..., None], 3, axis=2) if im.ndim == 2 else im[..., :3]
            _PHOTOS.append(np.ascontiguousarray(im.astype(np.uint8)))
    return _PHOTOS


def photo_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random window of a bundled photo, flipped, rotated by quarter turns and colour-jittered
    -> (height, width, 3) uint8 RGB."""
    photos = _photos()
    im = photos[int(rng.integers(len(photos)))]
    im = np.rot90(im, int(rng.integers(4)))
    h, w = im.shape[:2]
    frac = rng.uniform(0.35, 1.0)
    ch, cw = max(8, int(h * frac)), max(8, int(w * frac))
    y0, x0 = int(rng.integers(h - ch + 1)), int(rng.integers(w - cw + 1))
    win = im[y0:y0 + ch, x0:x0 + cw]
    if rng.random() < 0.5:
        win = win[:, ::-1]
    out = cv2.resize(np.ascontiguousarray(win), (width, height), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    gain = rng.uniform(0.6, 1.3) * rng.uniform(0.8, 1.2, size=3)
    return np.clip(out * gain.astype(np.float32), 0, 255).astype(np.uint8)


def sensor_effects(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real camera does to a frame: white balance, noise, blur, JPEG -> (H, W, 3) uint8.

    Args:
        rgb: (H, W, 3) uint8 RGB rendered frame.
        rng: the image's generator.
    """
    x = rgb.astype(np.float32) * rng.uniform(0.85, 1.15, size=3).astype(np.float32)  # white balance
    if rng.random() < 0.4:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.2)))
    if rng.random() < 0.6:
        x += rng.standard_normal(size=x.shape, dtype=np.float32) * np.float32(rng.uniform(1.0, 6.0))
    out = np.clip(x, 0, 255).astype(np.uint8)
    if rng.random() < 0.6:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def scene_background(rng: np.random.Generator, width: int, height: int, params: SceneParams) -> np.ndarray:
    """A background as `params` asks: a photo with chance `photo_backgrounds`, else procedural."""
    if params.photo_backgrounds > 0 and rng.random() < params.photo_backgrounds:
        return photo_background(rng, width, height)
    return random_background(rng, width, height)


def random_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random procedural background -> (height, width, 3) uint8 RGB.

    One of noise / gradient / stripes-or-checker / blurred blobs, half of the time blended with a
    second one, so that the network cannot learn a small set of backdrops. They are drawn at half
    resolution and upsampled: a quarter of the work, and the slight softness is camera-like.
    """
    w, h = max(8, (width + 1) // 2), max(8, (height + 1) // 2)
    kinds = list(BACKGROUNDS)
    img = BACKGROUNDS[kinds[int(rng.integers(len(kinds)))]](rng, w, h)
    if rng.random() < 0.5:
        other = BACKGROUNDS[kinds[int(rng.integers(len(kinds)))]](rng, w, h)
        alpha = float(rng.uniform(0.25, 0.75))
        img = img * (1 - alpha) + other * alpha
    img = np.clip(img, 0, 255).astype(np.uint8)
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_LINEAR)
