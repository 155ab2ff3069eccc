"""Checkpoints: written atomically, loaded without unpickling code.

A checkpoint is a plain dict of tensors and JSON-able values, so `torch.load(weights_only=True)`
reads it: the config as a dict, the model (and optionally optimizer) state, the epoch, the
training history and the objects the model was trained on (ids, names, diameters [m],
symmetry, 3D boxes [m]) so evaluation and export need nothing else.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from poselectr.config import Config, ConfigError
from runtime.errors import PoselectrError
from runtime.metadata import ModelMetadata
from runtime.model_file import atomic_write_bytes

FORMAT = "poselectr-checkpoint-1"


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write a checkpoint dict atomically (see module doc for its keys)."""
    payload = {"format": FORMAT, **payload}
    atomic_write_bytes(Path(path), lambda f: torch.save(payload, f))


def load_checkpoint(path: str | Path, expect_preset: str | None = None) -> dict[str, Any]:
    """Load a checkpoint safely (`weights_only=True`) and check what it is.

    Raises:
        PoselectrError: missing file, not a poselectr checkpoint, or of another preset.
    """
    path = Path(path)
    if not path.is_file():
        raise PoselectrError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickle with code, plain garbage...
        raise PoselectrError(
            f"{path} is not a readable poselectr checkpoint ({type(e).__name__}: "
            f"{str(e).splitlines()[0][:200]}); it may be truncated or from another tool"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise PoselectrError(f"{path} is not a poselectr checkpoint (format {FORMAT} expected)")
    try:
        cfg = Config.from_dict(ckpt["config"])
    except (KeyError, TypeError, ConfigError) as e:
        raise PoselectrError(f"{path} holds an unreadable config: {e}") from None
    if expect_preset is not None and cfg.preset != expect_preset:
        raise PoselectrError(
            f"{path} is a {cfg.preset!r} checkpoint but preset {expect_preset!r} was asked for; "
            f"pass --preset {cfg.preset} or another checkpoint"
        )
    ckpt["config_obj"] = cfg
    return ckpt


def model_from_checkpoint(path: str | Path, expect_preset: str | None = None):
    """(model in eval mode, Config, checkpoint dict) from a checkpoint file."""
    from poselectr.models import build_model
    from poselectr.models.coord_head import without_coordinate_head

    ckpt = load_checkpoint(path, expect_preset)
    cfg: Config = ckpt["config_obj"]
    model = build_model(cfg.model)
    # a last.pt of an --ema run holds the raw weights training goes on from and the average that
    # was validated (and that best.pt holds): users get the average
    state = ckpt["ema"]["model"] if "ema" in ckpt else ckpt["model"]
    # a last.pt of a run with the training-only coordinate head carries its weights too
    missing, unexpected = model.load_state_dict(without_coordinate_head(state), strict=False)
    if missing or unexpected:
        raise PoselectrError(
            f"{path}: weights do not fit the {cfg.preset}/{cfg.variant} model "
            f"(missing {missing[:4]}, unexpected {unexpected[:4]})"
        )
    return model.eval(), cfg, ckpt


def camera_roll_of(ckpt: dict, name: str = "checkpoint") -> tuple[float, float] | None:
    """The (lo, hi) camera roll [deg] of the views a checkpoint was trained on (recorded by
    `poselectr train` from its data's `synth_info.json`), or None when it does not say."""
    from runtime.metadata import camera_roll_range

    value = ckpt.get("camera_roll")
    if value is None:
        return None
    try:
        return camera_roll_range(value)
    except (TypeError, ValueError) as e:
        raise PoselectrError(f"{name}: its camera_roll is malformed ({e}); retrain it or drop the key") from None


def model_metadata(cfg: Config, objects, calibration_hash: str = "",
                   camera_roll: tuple[float, float] | None = None) -> ModelMetadata:
    """The runtime contract (`runtime.metadata.ModelMetadata`) of a model of `cfg` trained on
    `objects` (`runtime.metadata.ObjectInfo`, metres): what `poselectr export` writes into the
    model file, and what bench and the benchmarks feed their own exports."""
    from poselectr import __version__

    return ModelMetadata(input_size=cfg.model.input_size, objects=tuple(objects),
                         translation=cfg.model.translation, rotation=cfg.model.rotation,
                         preset=cfg.preset, variant=cfg.variant, crop_geometry=cfg.model.crop_geometry,
                         model_config=cfg.to_dict()["model"], calibration_hash=calibration_hash,
                         camera_roll=camera_roll, version=__version__)
