"""The runtime contract carried inside every exported ONNX file (`metadata_props`).

Export writes it, the runtime reads it: input size, normalization, colour order, translation
and rotation parameterization (files without `rotation` predate it and are egocentric), objects
(ids, names, diameters [m], symmetry, 3D box [m], outline points [m] for tracking, the fitted
off-axis depth correction, the fitted box refinement, the paint check's points and spins), the model
config and the calibration set's hash. One JSON document under the key ``poselectr``.

Model I/O, fixed since schema version 1 (version 2 adds the objects' depth corrections, version 3
their box refinements, version 4 their paint checks, version 5 the camera rolls of the training
views):
    inputs  ``image``     (B, 3, S, S) float32, normalized as `mean`/`std` say, colour `colour`
            ``obj_index`` (B,) int64, index into `objects` (not the BOP object id)
            ``crop_geometry`` (B, 3) float32, only where `crop_geometry` is true: each crop's
                          `runtime.geometry.crop_geometry` (its ray and size / f)
    outputs ``pose``      (B, 12) float32: 9 rotation entries row-major, 3 translation codes
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from runtime.errors import PoselectrError

METADATA_KEY = "poselectr"
# Version 2 adds `ObjectInfo.depth_correction`. Files without one are still written as version 1,
# so older runtimes read them; a runtime from before version 2 refuses a corrected file ("upgrade
# the runtime") instead of silently decoding it without its correction.
# Version 3 adds `ObjectInfo.box_fit`, written only by files that carry one, for the same reason;
# version 4 `ObjectInfo.paint` and `spins` (`runtime.paint_check`); version 5
# `ModelMetadata.camera_roll` (`runtime.test_time_crops.check_turns`).
SCHEMA_VERSION = 5
READABLE_VERSIONS = (1, 2, 3, 4, 5)
INPUT_IMAGE = "image"
INPUT_OBJECT = "obj_index"
INPUT_GEOMETRY = "crop_geometry"
OUTPUT_POSE = "pose"


OUTLINE_POINTS = 64


class MetadataError(PoselectrError, ValueError):
    """The model file's metadata is missing, malformed or of an unknown schema."""


def _point(p: Any) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in p)  # ValueError for a point of another length
    return (x, y, z)


def _numbers(c: Any, field: str, what: str) -> tuple[float, ...]:
    """A list of two finite numbers, or empty; a ValueError naming `field` otherwise."""
    try:
        c = tuple(float(v) for v in c) if isinstance(c, (list, tuple)) else None
    except (TypeError, ValueError):
        c = None
    if c is None or len(c) not in (0, 2) or not all(math.isfinite(v) for v in c):
        raise ValueError(f"{field} must be {what} or empty (`poselectr fit-depth` writes it)")
    return c


def _depth_correction(c: Any) -> tuple[float, ...]:
    return _numbers(c, "depth_correction", "two finite numbers (c0, c1)")


def _box_fit(c: Any) -> tuple[float, ...]:
    what = "(weight in [0, 1], log_bias)"
    c = _numbers(c, "box_fit", what)
    if c and not 0.0 <= c[0] <= 1.0:
        raise ValueError(f"box_fit must be {what} or empty (`poselectr fit-depth` writes it), got {c}")
    return c


def _rows(c: Any, field: str, width: int, what: str) -> tuple[tuple[float, ...], ...]:
    """A list of rows of `width` finite numbers, or empty; a ValueError naming `field` otherwise."""
    try:
        rows = tuple(tuple(float(v) for v in r) for r in c)
    except (TypeError, ValueError):
        rows = None
    if rows is None or not all(len(r) == width and all(math.isfinite(v) for v in r) for r in rows):
        raise ValueError(f"{field} must be rows of {width} finite numbers ({what}) or empty "
                         "(`poselectr fit-depth --paint-check` writes it)")
    return rows


def _spins(c: Any) -> tuple[tuple[float, ...], ...]:
    rows = _rows(c, "spins", 9, "3x3 rotations, row-major")
    for r in rows:
        S = np.array(r).reshape(3, 3)
        if np.abs(S @ S.T - np.eye(3)).max() > 1e-3 or np.linalg.det(S) < 0:
            raise ValueError(f"spins must be rotations (`poselectr fit-depth --paint-check` writes "
                             f"them), got {list(r)}")
    return rows


def depth_coefficients(objects: Sequence[ObjectInfo], obj_ids: Sequence[int]) -> np.ndarray:
    """(B, 2) `runtime.geometry.correct_depth` coefficients of the objects `obj_ids` (B,) name;
    zeros for objects without a correction."""
    by_id = {o.obj_id: o.depth_correction for o in objects}
    return np.array([by_id.get(int(i)) or (0.0, 0.0) for i in obj_ids], dtype=np.float64).reshape(-1, 2)


def same_depth_correction(a: Sequence[ObjectInfo], b: Sequence[ObjectInfo]) -> bool:
    """Whether two object lists (of a checkpoint, of model files) decode translations alike: the
    same depth corrections, box refinements and, where those are on, outlines, and the same
    paint checks."""
    def decoding(objects: Sequence[ObjectInfo]) -> list:
        return [(o.depth_correction, o.box_fit, o.outline if o.box_fit else (), o.paint, o.spins)
                for o in objects]

    return decoding(a) == decoding(b)


@dataclass(frozen=True)
class ObjectInfo:
    """One object the model knows. Lengths in metres.

    `outline`: up to `OUTLINE_POINTS` points of the model's convex hull, model frame [m]: at any
    pose the box of their projection is close to the box of the object's silhouette (the box a
    detector draws, which the network was trained on), where the 3D box's centre is not (a cone
    seen from above projects its centre 17% of the box off its silhouette's). Empty for files
    exported before it existed; the tracker then centres boxes on the 3D box's centre.

    `depth_correction`: (c0, c1) of `runtime.geometry.correct_depth`, fitted on validation scenes
    by `poselectr fit-depth`; every decoder of the model's outputs applies it. Empty: none.

    `box_fit`: (weight, log_bias) of `runtime.box_fit.refine_batch`, fitted on validation
    scenes by `poselectr fit-depth` (needs `outline`); decoders apply it to boxes from outside
    (a detector, a boxes file), not to boxes the tracker made. Empty: none.

    `paint`: (x, y, z [m], nx, ny, nz, r, g, b [0-255]) surface points, and `spins`: row-major
    3x3 rotations of the model frame onto its own shape that the object's paint breaks (turns
    about an axis of revolution), for `runtime.paint_check`; `poselectr fit-depth
    --paint-check` writes both, for the objects whose validation crops it helps. Decoders given
    the crops keep the spin whose paint matches best. Empty: none.
    """

    obj_id: int
    name: str
    diameter: float
    symmetric: bool
    bbox_min: tuple[float, float, float]
    bbox_size: tuple[float, float, float]
    outline: tuple[tuple[float, float, float], ...] = ()
    depth_correction: tuple[float, ...] = ()
    box_fit: tuple[float, ...] = ()
    paint: tuple[tuple[float, ...], ...] = ()
    spins: tuple[tuple[float, ...], ...] = ()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObjectInfo:
        """From its JSON form (model metadata, checkpoints); KeyError / ValueError / TypeError
        on a missing or malformed field, for the caller to name its file."""
        obj_id = int(d["obj_id"])
        try:
            outline = tuple(_point(p) for p in d.get("outline", ()))
            box_fit = _box_fit(d.get("box_fit", ()))
            if box_fit and not outline:  # refine_batch would skip it without a word
                raise ValueError("box_fit needs the object's outline (export with --models, or "
                                 "refit with `poselectr fit-depth`)")
            depth_correction = _depth_correction(d.get("depth_correction", ()))
            paint = _rows(d.get("paint", ()), "paint", 9, "point, normal, colour")
            spins = _spins(d.get("spins", ()))
            if bool(paint) != bool(spins):  # the check needs both; one alone does nothing
                raise ValueError("paint and spins come together (`poselectr fit-depth --paint-check` "
                                 "writes both)")
        except (TypeError, ValueError) as e:
            raise ValueError(f"object {obj_id}: {e}") from None
        return cls(obj_id=obj_id, name=str(d["name"]), diameter=float(d["diameter"]),
                   symmetric=bool(d["symmetric"]),
                   bbox_min=tuple(float(v) for v in d["bbox_min"]),
                   bbox_size=tuple(float(v) for v in d["bbox_size"]),
                   outline=outline, depth_correction=depth_correction, box_fit=box_fit,
                   paint=paint, spins=spins)

    def corners(self) -> list[tuple[float, float, float]]:
        """The 8 corners [m] of the model's axis-aligned 3D box."""
        (x0, y0, z0), (sx, sy, sz) = self.bbox_min, self.bbox_size
        return [
            (x0 + i * sx, y0 + j * sy, z0 + k * sz) for i in (0, 1) for j in (0, 1) for k in (0, 1)
        ]


def camera_roll_range(value) -> tuple[float, float]:
    """(lo, hi) [deg] from two numbers with -180 <= lo <= hi <= 180 (ValueError otherwise)."""
    lo, hi = (float(v) for v in value)
    if not -180.0 <= lo <= hi <= 180.0:
        raise ValueError(f"camera_roll must be (lo, hi) with -180 <= lo <= hi <= 180 deg, got {value!r}")
    return (lo, hi)


@dataclass(frozen=True)
class ModelMetadata:
    """Everything the runtime needs to preprocess inputs and decode outputs."""

    input_size: int
    objects: tuple[ObjectInfo, ...]
    translation: str = "site"
    rotation: str = "egocentric"
    colour: str = "RGB"
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    crop_scale: float = 1.2
    precision: str = "fp32"
    preset: str = "edge"
    variant: str = "full"
    model_config: dict[str, Any] = field(default_factory=dict)
    calibration_hash: str = ""
    # the graph takes a third input, INPUT_GEOMETRY (a model trained with `--crop-geometry`)
    crop_geometry: bool = False
    # (lo, hi) camera roll about the optical axis [deg] of the views the model was trained on;
    # (-180, 180): every roll, so crops turned by right angles (`--test-time-crops 4`) show it
    # views it knows; None: not recorded (real data, or files before it): no turned crops
    camera_roll: tuple[float, float] | None = None
    version: str = ""
    # written as the oldest version that holds the file's contents (see SCHEMA_VERSION), so it is
    # not part of what the metadata says
    schema_version: int = field(default=SCHEMA_VERSION, compare=False)

    def object_index(self, obj_id: int) -> int:
        """Index of BOP object id `obj_id` in `objects` (the model's `obj_index` input)."""
        for i, o in enumerate(self.objects):
            if o.obj_id == obj_id:
                return i
        known = ", ".join(str(o.obj_id) for o in self.objects)
        raise MetadataError(f"object id {obj_id} is not one this model knows ({known})")

    def to_json(self) -> str:
        d = asdict(self)
        if not d["crop_geometry"]:
            del d["crop_geometry"]  # files of two-input models stay readable by runtimes before it
        if d["camera_roll"] is None:
            del d["camera_roll"]
        for o in d["objects"]:
            for key in ("depth_correction", "box_fit", "paint", "spins"):
                if not o[key]:
                    del o[key]  # files without them stay byte-identical
        d["schema_version"] = (5 if self.camera_roll is not None
                               else 4 if any(o.spins for o in self.objects)
                               else 3 if any(o.box_fit for o in self.objects)
                               else 2 if any(o.depth_correction for o in self.objects) else 1)
        return json.dumps(d, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> ModelMetadata:
        redo = "re-export the model with `poselectr export`"
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise MetadataError(f"poselectr metadata is not valid JSON: {e}; {redo}") from None
        if not isinstance(d, dict):
            raise MetadataError(f"poselectr metadata must be a JSON object, got a "
                                f"{type(d).__name__}; {redo}")
        version = d.get("schema_version")
        if version not in READABLE_VERSIONS:
            raise MetadataError(
                f"metadata schema version {version!r} is not supported by this runtime "
                f"(it reads versions {READABLE_VERSIONS[0]}-{READABLE_VERSIONS[-1]}); re-export the model "
                "with this version of poselectr or upgrade the runtime"
            )
        try:
            objects = tuple(ObjectInfo.from_dict(o) for o in d.pop("objects"))
            for key in ("mean", "std"):
                d[key] = tuple(d[key])
            if d.get("camera_roll") is not None:
                d["camera_roll"] = camera_roll_range(d["camera_roll"])
            return ModelMetadata(objects=objects, **d)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            # int("x"), float("big"), a string where a list belongs...: all mean the same thing
            what = f"missing {e}" if isinstance(e, KeyError) else str(e)
            raise MetadataError(
                f"poselectr metadata is incomplete or malformed ({what}); {redo}"
            ) from None
