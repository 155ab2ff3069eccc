"""The exported model file, torch-free: its poselectr metadata read, checked and written, and the
file itself written atomically.

Export, quantization, the runtime and bench all go through here, so the metadata contract
(`runtime.metadata.ModelMetadata`) is written and read in one place. Reading needs only
onnxruntime (the base install) or onnx; writing takes an `onnx.ModelProto` the caller made, so
this module imports neither torch nor poselectr, and onnx only when asked to read through it.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from runtime.errors import PoselectrError
from runtime.geometry import ROTATION_MODES, TRANSLATION_MODES
from runtime.metadata import METADATA_KEY, OUTLINE_POINTS, MetadataError, ModelMetadata

COLOURS = ("RGB", "BGR")


def atomic_write_bytes(path: Path, write: Callable[[IO[bytes]], Any]) -> None:
    """Call `write(file)` on a temporary file beside `path`, fsync, then rename over `path`.

    A crash at any point leaves either the old file or the new one, never half of one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            # mkstemp's file is private (0600): give it the mode a plain open() would (the old
            # file's, else 0666 less the umask), or a service account cannot load the model
            os.chmod(tmp, _mode_for(path))
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _mode_for(path: Path) -> int:
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0o022)  # the only way to read it; set back at once
        os.umask(umask)
        return 0o666 & ~umask


def write_model(proto: Any, path: str | Path) -> None:
    """Serialize an `onnx.ModelProto` into a temporary file beside `path`, then rename: never a
    half-written model."""
    data = proto.SerializeToString()
    atomic_write_bytes(Path(path), lambda f: f.write(data))


def set_metadata(proto: Any, metadata: ModelMetadata) -> None:
    """Replace the metadata properties of an `onnx.ModelProto` with `metadata` (in place)."""
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, metadata.to_json()


def metadata_props(path: str | Path) -> dict[str, str]:
    """A model file's metadata properties, read without its weights (onnx when installed,
    otherwise an onnxruntime session)."""
    path = Path(path)
    if not path.is_file():
        raise PoselectrError(f"{path}: no such model file; give the path of a .onnx file written "
                             "by `poselectr export`")
    try:
        import onnx
    except ModuleNotFoundError:
        import onnxruntime as ort

        try:
            sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's errors share no public base class
            raise _not_onnx(path, e) from None
        return dict(sess.get_modelmeta().custom_metadata_map)
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # onnx raises DecodeError and friends with no common base
        raise _not_onnx(path, e) from None
    return {p.key: p.value for p in proto.metadata_props}


def _not_onnx(path: Path, e: Exception) -> PoselectrError:
    return PoselectrError(f"{path} is not an ONNX model ({type(e).__name__}); give a .onnx "
                          "file written by `poselectr export`")


def read_metadata(path: str | Path) -> ModelMetadata:
    """The checked runtime contract of a model file (see `parse_metadata`)."""
    return parse_metadata(Path(path), metadata_props(path))


def parse_metadata(path: Path, props: dict[str, str]) -> ModelMetadata:
    """The checked runtime contract from a model file's metadata properties (any backend).

    Raises:
        MetadataError: no poselectr entry, an unknown schema, or values that would make
            preprocessing or decoding wrong.
    """
    if METADATA_KEY not in props:
        found = ", ".join(sorted(props)) or "none"
        raise MetadataError(
            f"{path} has no '{METADATA_KEY}' metadata (metadata keys found: {found}); "
            "it was not written by `poselectr export`, so its preprocessing and outputs are "
            "unknown — export the model with poselectr"
        )
    try:
        meta = ModelMetadata.from_json(props[METADATA_KEY])
    except MetadataError as e:
        raise MetadataError(f"{path}: {e}") from None
    problems = _metadata_problems(meta)
    if problems:
        raise MetadataError(
            f"{path}: invalid poselectr metadata: {'; '.join(problems)}; re-export the "
            "model with `poselectr export`"
        )
    return meta


def _metadata_problems(meta: ModelMetadata) -> list[str]:
    """What in otherwise well-formed metadata would make preprocessing or decoding wrong."""
    problems = []
    size = meta.input_size
    if isinstance(size, bool) or not isinstance(size, int) or size <= 0:
        problems.append(f"input_size must be a positive integer, got {meta.input_size!r}")
    if meta.translation not in TRANSLATION_MODES:
        problems.append(f"translation mode {meta.translation!r} is not one of {TRANSLATION_MODES}")
    if meta.rotation not in ROTATION_MODES:
        problems.append(f"rotation mode {meta.rotation!r} is not one of {ROTATION_MODES}")
    if meta.colour not in COLOURS:
        problems.append(f"colour {meta.colour!r} is not one of {COLOURS}")
    for key in ("mean", "std"):
        v = getattr(meta, key)
        if len(v) != 3 or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in v):
            problems.append(f"{key} must be 3 finite numbers, got {v!r}")
    if len(meta.std) == 3 and not all(isinstance(x, (int, float)) and x > 0 for x in meta.std):
        problems.append(f"std must be positive, got {meta.std!r}")
    if not (isinstance(meta.crop_scale, (int, float)) and meta.crop_scale > 0):
        problems.append(f"crop_scale must be positive, got {meta.crop_scale!r}")
    if not isinstance(meta.crop_geometry, bool):
        problems.append(f"crop_geometry must be true or false, got {meta.crop_geometry!r}")
    if not meta.objects:
        problems.append("no objects")
    for o in meta.objects:
        if len(o.outline) > OUTLINE_POINTS or not np.all(np.isfinite(np.asarray(o.outline, dtype=float))):
            problems.append(f"object {o.obj_id}'s outline must be at most {OUTLINE_POINTS} finite points, "
                            f"got {len(o.outline)}")
    ids = [o.obj_id for o in meta.objects]
    if len(set(ids)) != len(ids):
        problems.append(f"object ids repeat: {ids}")
    return problems
