"""Which objects get the paint check: the shape's own spins from its mesh, and the per-object
switch decided on validation crops (`poselectr.paint_fit`, `poselectr.data.shape_symmetry`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from poselectr import paint_fit
from poselectr.evaluate import PoseRecord, score
from runtime.metadata import ObjectInfo


def test_with_paint_finds_the_solids_of_revolution_of_a_bop_root(tmp_path):
    from poselectr.data.bop import BopReader
    from poselectr.synth.generate import SplitSpec, SynthConfig, generate, scaled_linemod_k
    from poselectr.synth.objects import builtin_objects

    cfg = SynthConfig(width=160, height=120, K=scaled_linemod_k(160, 120), splits=(SplitSpec("train", 1, 1),),
                      images_per_scene=1, seed=0)
    generate(tmp_path, builtin_objects(["block", "can", "dumbbell"]), cfg, workers=1, progress=False)
    reader = BopReader(tmp_path)
    objects = tuple(reader.objects[i].info() for i in reader.obj_ids) + (
        ObjectInfo(42, "absent", 0.1, False, (0, 0, 0), (0.1, 0.1, 0.1)),)
    out = {o.name: o for o in paint_fit.with_paint(objects, tmp_path)}
    assert out["dumbbell"].spins and len(out["dumbbell"].paint) > 500
    # the can is a declared symmetry (ADD-S), the block's flips are not turns about an axis
    assert not out["can"].spins and not out["block"].spins and not out["absent"].spins
    spins = np.array(out["dumbbell"].spins).reshape(-1, 3, 3)
    np.testing.assert_allclose(spins @ np.array([1.0, 0.0, 0.0]), np.tile([1.0, 0.0, 0.0], (len(spins), 1)),
                               atol=1e-6)  # all turns about its bar, the model's x axis


def _object(obj_id: int, name: str) -> ObjectInfo:
    spins = ((1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),)
    return ObjectInfo(obj_id, name, 0.2, False, (-0.1, -0.1, -0.1), (0.2, 0.2, 0.2),
                      paint=((0.0,) * 9,), spins=spins)


class _Crops:
    """The bits of an `EvaluationSet` fit_objects reads: batches in record order, and score."""

    def __init__(self, records, objects, points):
        self.records, self.objects, self.points = records, objects, points

    def batches(self, batch_size):
        for i in range(0, len(self.records), batch_size):
            rows = self.records[i:i + batch_size]
            n = len(rows)
            yield {"obj_id": np.array([r.obj_id for r in rows]), "image": np.zeros((n, 3, 8, 8)),
                   "K": np.tile(np.eye(3), (n, 1, 1)), "box": np.zeros((n, 3))}

    def score(self, records):
        return score(records, list(self.objects), self.points)


@pytest.mark.parametrize("odd_gain", [True, False])
def test_the_check_is_kept_only_for_objects_it_helps_on_both_halves(monkeypatch, odd_gain):
    helped, hurt = _object(1, "helped"), _object(2, "hurt")
    flip = np.diag([1.0, -1.0, -1.0])
    R_true, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    records = []
    for im in range(40):
        # "helped": the network flipped every crop and the check turns it back (on the odd ids
        # only if odd_gain); "hurt": the network was right and the check flips it
        records.append(PoseRecord(1, 0, im, flip, t, R_true, t))
        records.append(PoseRecord(2, 0, im, R_true, t, R_true, t))

    def fake_resolve(R, t, obj_ids, crops, K, squares, objects):
        assert {o.obj_id for o in objects if o.spins} <= {1, 2}
        return R @ flip, np.zeros(len(R), dtype=np.int64)

    monkeypatch.setattr(paint_fit, "resolve_batch", fake_resolve)
    if not odd_gain:
        records = [replace(r, R_est=R_true) if r.obj_id == 1 and r.im_id % 2 else r for r in records]
    bar = np.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.0, 0.08]])
    crops = _Crops(records, (helped, hurt), {1: bar, 2: bar})
    kept, gains = paint_fit.fit_objects(crops, records, (helped, hurt), batch_size=16)
    assert gains["helped"][0] == pytest.approx(100.0)
    assert gains["hurt"] == pytest.approx((-100.0, -100.0))
    assert not kept[1].spins and not kept[1].paint
    assert bool(kept[0].spins) is odd_gain
