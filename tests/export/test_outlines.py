"""`export --models`: outlines for checkpoints trained before they existed, from the right meshes only."""

from dataclasses import replace

import numpy as np
import pytest

from export.commands.export import with_outlines
from poselectr.data.bop import BopReader
from runtime.errors import PoselectrError


def test_outlines_are_filled_from_the_bop_root_and_checked_against_it(small_bop):
    reader = BopReader(small_bop)
    fresh = tuple(reader.info(i) for i in reader.obj_ids)  # what training now writes
    assert all(0 < len(o.outline) <= 64 for o in fresh)
    for o in fresh:  # the outline lies in the object's 3D box
        p = np.asarray(o.outline)
        assert np.all(p >= np.asarray(o.bbox_min) - 1e-6)
        assert np.all(p <= np.asarray(o.bbox_min) + np.asarray(o.bbox_size) + 1e-6)
    old = tuple(replace(o, outline=()) for o in fresh)  # a checkpoint from before
    assert with_outlines(old, small_bop) == fresh
    kept = (replace(fresh[0], outline=((0.0, 0.0, 0.0),)),) + old[1:]
    assert with_outlines(kept, small_bop)[0].outline == ((0.0, 0.0, 0.0),)  # its own are kept
    with pytest.raises(PoselectrError, match="has no object 99"):
        with_outlines((replace(old[0], obj_id=99),), small_bop)
    with pytest.raises(PoselectrError, match="the BOP root the model was trained on"):
        with_outlines((replace(old[0], diameter=old[0].diameter * 1.2),), small_bop)
