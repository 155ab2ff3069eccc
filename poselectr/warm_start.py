"""Warm starts: a new training run from another run's weights (`poselectr train --init`).

Fresh optimizer and schedule; the weights carried over where the models agree, grown where they
differ in ways that have a defined start (more objects, the fine-features branch, a larger input).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

from poselectr.checkpoint import load_checkpoint
from poselectr.config import Config
from poselectr.models.coord_head import PREFIX as COORD_PREFIX
from poselectr.models.coord_head import without_coordinate_head
from poselectr.models.head import GEOMETRY_PREFIX, resample_node_weights
from poselectr.models.head import NODE_WEIGHT_KEY as HEAD_NODE_WEIGHT
from poselectr.models.poselectr import FINE_PREFIX
from runtime.errors import PoselectrError

log = logging.getLogger("poselectr.train")


def init_from_checkpoint(model, cfg: Config, path: str | Path) -> list[str]:
    """Start `model` from the weights of the checkpoint at `path` (weights only: a new run's
    optimizer and schedule start fresh).

    The checkpoint's model config must equal `cfg.model`, except for the number of objects: a
    model of other objects (the built-ins' edge model for LM-O, say) gives every tensor but the
    per-object output layer, which keeps its fresh identity-pose initialisation. And a model
    without `fine_features` may start one with it: the branch starts at zero, so the new model
    computes exactly the old one's poses until it trains; so may a model without the
    `crop_geometry` input start one with it (the same reason). And a model of another input size
    (`--input-size`) takes every tensor: only the head's first layer depends on the node grid,
    and it is resampled to the new grid (`_regrid_state` here).

    The training-only coordinate head (if attached) always starts fresh, whether or not the
    checkpoint's run trained one.

    Returns:
        The names of the tensors left at their initialisation (for the same model: none, or the
        coordinate head's).
    """
    ck = load_checkpoint(path)
    theirs = ck["config_obj"].model
    # a model without the fine-features branch starts one with it: the branch starts at zero
    grown = cfg.model.fine_features and not theirs.fine_features
    # and one without the crop-geometry input starts one with it: its weights start at zero too
    grown_geometry = cfg.model.crop_geometry and not theirs.crop_geometry
    if replace(theirs, num_objects=cfg.model.num_objects, fine_features=cfg.model.fine_features,
               input_size=cfg.model.input_size, crop_geometry=cfg.model.crop_geometry) != cfg.model \
            or (theirs.fine_features and not cfg.model.fine_features) \
            or (theirs.crop_geometry and not cfg.model.crop_geometry):
        raise PoselectrError(f"--init {path}: that checkpoint is a different model "
                             f"({ck['config_obj'].preset}/{ck['config_obj'].variant}); pass the same "
                             "--preset/--variant/--backbone it was trained with")
    # the training-only coordinate head starts fresh, whether or not that run had one
    state = without_coordinate_head(ck["model"])
    if theirs.input_size != cfg.model.input_size:
        state = _regrid_state(state, model, theirs.grid_size(), cfg.model.grid_size())
        log.info("init: input %d -> %d px; the head's first layer resampled from a %dx%d to a %dx%d "
                 "node grid", theirs.input_size, cfg.model.input_size, theirs.grid_size(),
                 theirs.grid_size(), cfg.model.grid_size(), cfg.model.grid_size())
    if theirs.num_objects == cfg.model.num_objects:
        missing, unexpected = model.load_state_dict(state, strict=False)
        if unexpected or any(not (k.startswith(COORD_PREFIX) or (grown and k.startswith(FINE_PREFIX))
                                  or (grown_geometry and k.startswith(GEOMETRY_PREFIX)))
                             for k in missing):
            raise PoselectrError(f"--init {path}: weights do not fit this model (missing {missing[:4]}, "
                                 f"unexpected {unexpected[:4]})")
        return sorted(missing)
    own = model.state_dict()
    taken = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    fresh = sorted(k for k in own if k not in taken)
    model.load_state_dict({**own, **taken})
    log.info("init: %d of %d tensors from %s (%d objects there, %d here); left fresh: %s",
             len(taken), len(own), path, theirs.num_objects, cfg.model.num_objects, ", ".join(fresh))
    return fresh


def _regrid_state(state: dict, model, old_side: int, new_side: int) -> dict:
    """A state dict of a model on an `old_side`-wide node grid, for `model` on a `new_side` one:
    every layer but the grid's own is size-free. The graph block's polynomials are constants of
    the grid (the model's own are kept) and the head's first layer reads the flattened nodes
    (resampled over the grid, `resample_node_weights`)."""
    own = model.state_dict()
    out = {}
    for k, v in state.items():
        if k.endswith(".polynomials"):
            out[k] = own[k]
        elif k == HEAD_NODE_WEIGHT:
            out[k] = resample_node_weights(v, old_side, new_side)
        else:
            out[k] = v
    return out
