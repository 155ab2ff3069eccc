"""The box refinement: the translation whose projected outline fills the detection box."""

from dataclasses import replace

import numpy as np
import pytest

from runtime.box_fit import box_edges, fit_translation, projected_extent, refine_batch, sides_to_fit
from runtime.metadata import MetadataError, ModelMetadata, ObjectInfo
from runtime.postprocess import Detection, decode_outputs

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
# a 100 x 60 x 40 mm box's corners and face centres: an outline whose extremes are corners
CORNERS = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.03, 0.03) for z in (-0.02, 0.02)])
OUTLINE = np.vstack([CORNERS, np.eye(3) * 0.01])


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _box_of(R, t) -> np.ndarray:
    """The (x, y, w, h) box whose pixel edges are the outline's projected extent."""
    u0, u1, v0, v1 = projected_extent(R, t, OUTLINE, K)
    return np.array([u0 + 0.5, v0 + 0.5, u1 - u0, v1 - v0])


@pytest.mark.parametrize("seed", range(5))
def test_the_true_translation_is_recovered_from_its_box_given_the_rotation(seed):
    R, t = _rotation(seed), np.array([0.04, -0.03, 0.6])
    box = _box_of(R, t)
    start = t * np.array([1.0, 1.0, 1.04]) + [0.004, -0.003, 0.0]  # a network's 4% / 5 mm off
    fit = fit_translation(R, start, OUTLINE, K, box)
    np.testing.assert_allclose(fit, t, atol=1e-6)
    assert np.linalg.norm(start - t) > 0.02


def test_the_fit_relinearises_until_its_extreme_points_settle():
    # on a round outline the extreme point along each side moves with the viewing direction: a
    # start 10 cm off sees other extremes than the truth, so one linear solve is not the fit
    d = np.random.default_rng(0).normal(size=(400, 3))
    ellipsoid = d / np.linalg.norm(d, axis=1, keepdims=True) * [0.05, 0.03, 0.04]
    R, t = _rotation(7), np.array([0.12, -0.08, 0.55])
    u0, u1, v0, v1 = projected_extent(R, t, ellipsoid, K)
    box = np.array([u0 + 0.5, v0 + 0.5, u1 - u0, v1 - v0])
    start = np.array([0.02, 0.02, 0.55 * 1.05])
    fit = fit_translation(R, start, ellipsoid, K, box, agreement=10.0)  # every side, 100 px off
    np.testing.assert_allclose(fit, t, atol=1e-6)  # one solve is 6 mm off in depth


def test_box_edges_are_pixel_edges_of_bop_boxes():
    # a box of whole pixels x..x+w-1 with centres on integers spans x-0.5 .. x+w-0.5
    np.testing.assert_allclose(box_edges([10, 20, 5, 7]), [9.5, 14.5, 19.5, 26.5])


def test_an_occluded_side_is_left_out_and_the_others_still_fix_the_translation():
    R, t = _rotation(1), np.array([0.0, 0.0, 0.7])
    box = _box_of(R, t)
    cut = box.copy()
    cut[2] *= 0.7  # the right 30% hidden behind another object
    keep = sides_to_fit(R, t * [1, 1, 1.02], OUTLINE, K, cut, None)
    assert keep.tolist() == [True, False, True, True]
    np.testing.assert_allclose(fit_translation(R, t * [1, 1, 1.02], OUTLINE, K, cut), t, atol=1e-6)
    # fitted to all four sides, the cut box would pull the object away
    fooled = fit_translation(R, t * [1, 1, 1.02], OUTLINE, K, cut, agreement=10.0)
    assert fooled[2] > t[2] * 1.05


def test_a_loose_box_is_not_taken_for_the_objects_size():
    R, t = _rotation(5), np.array([0.01, 0.0, 0.6])
    box = _box_of(R, t)
    loose = box + np.array([-0.15, -0.15, 0.3, 0.3]) * max(box[2:])  # drawn by hand, 15% around
    start = t * [1, 1, 1.02]
    assert not sides_to_fit(R, start, OUTLINE, K, loose, None).any()
    assert fit_translation(R, start, OUTLINE, K, loose) is None
    out, _ = refine_batch(R[None], start[None], [1], K, loose[None], _objects((1.0, 0.0)))
    np.testing.assert_allclose(out[0], start)


def test_a_thin_boxs_short_sides_are_held_to_their_own_extent():
    # a 200 x 20 x 20 mm rod seen side on, its left end occluded: a 3-deg tilt makes its projected
    # height 50% too tall; held to the box's width the top and bottom would pass and fix the depth
    rod = np.array([[x, y, z] for x in (-0.1, 0.1) for y in (-0.01, 0.01) for z in (-0.01, 0.01)])
    R, t = np.eye(3), np.array([0.0, 0.0, 0.6])
    u0, u1, v0, v1 = projected_extent(R, t, rod, K)
    box = np.array([u0 + 0.5 + 40, v0 + 0.5, u1 - u0 - 40, v1 - v0])  # 40 px of it hidden
    c, s = np.cos(np.deg2rad(3)), np.sin(np.deg2rad(3))
    tilted = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert sides_to_fit(tilted, t, rod, K, box, None).tolist() == [False, True, False, False]
    assert fit_translation(tilted, t, rod, K, box) is None  # no pair left: the depth stays


def test_sides_on_the_frame_edge_are_left_out_and_a_box_without_a_pair_gives_none():
    R, t = _rotation(2), np.array([0.0, 0.0, 0.7])
    box = _box_of(R, t)
    W = int(box[0] + box[2] + 0.5)  # the right side on the frame's edge
    assert sides_to_fit(R, t, OUTLINE, K, box, (W, 480)).tolist() == [True, False, True, True]
    assert sides_to_fit(R, t, OUTLINE, K, box, None).all()
    cut = box.copy()
    cut[[2, 3]] *= 0.6  # right and bottom hidden: no pair of opposite sides
    assert fit_translation(R, t, OUTLINE, K, cut) is None


def _objects(box_fit=(0.25, 0.0), outline=OUTLINE):
    return (ObjectInfo(1, "box", 0.12, False, (-0.05, -0.03, -0.02), (0.1, 0.06, 0.04),
                       outline=tuple(map(tuple, outline)), box_fit=box_fit),)


def test_refine_batch_blends_the_fit_by_its_weight_after_its_bias():
    R, t = _rotation(3), np.array([0.02, 0.01, 0.5])
    box = _box_of(R, t)
    start = t * 1.04
    for weight, bias in [(0.0, 0.0), (0.25, 0.0), (1.0, 0.0), (1.0, 0.01)]:
        out, fits = refine_batch(R[None], start[None], [1], K, box[None], _objects((weight, bias)))
        np.testing.assert_allclose(fits[0], t, atol=1e-6)
        np.testing.assert_allclose(out[0], (1 - weight) * start + weight * t * np.exp(-bias), atol=1e-6)
    out, fits = refine_batch(R[None], start[None], [1], K, box[None], _objects(()))  # no box_fit
    assert np.isnan(fits).all() and np.allclose(out[0], start)  # no work for a decoder
    out, fits = refine_batch(R[None], start[None], [1], K, box[None], _objects(()), fit_unrefined=True)
    np.testing.assert_allclose(out[0], start)
    np.testing.assert_allclose(fits[0], t, atol=1e-6)  # the raw fit fit-depth learns from
    out, fits = refine_batch(R[None], start[None], [1], K, box[None], _objects(outline=()))
    assert np.isnan(fits).all() and np.allclose(out[0], start)


def test_the_decoder_refines_by_given_boxes_only_not_by_the_trackers():
    R, t = _rotation(4), np.array([0.0, 0.02, 0.6])
    box = tuple(_box_of(R, t))
    meta = ModelMetadata(input_size=64, objects=_objects((1.0, 0.0)), translation="absolute")
    raw = np.concatenate([R.reshape(9), t * 1.05])[None]
    squares = np.array([[box[0] + box[2] / 2, box[1] + box[3] / 2, max(box[2:])]])
    given = decode_outputs(raw, [Detection(1, box)], squares, K, meta, (640, 480))[0]
    np.testing.assert_allclose(given.t, t, atol=1e-6)
    tracked = decode_outputs(raw, [Detection(1, box, tracked=True)], squares, K, meta, (640, 480))[0]
    np.testing.assert_allclose(tracked.t, t * 1.05)
    plain = replace(meta, objects=_objects(()))
    np.testing.assert_allclose(decode_outputs(raw, [Detection(1, box)], squares, K, plain)[0].t, t * 1.05)


def test_box_fit_travels_in_the_metadata_as_schema_3_and_bad_values_are_refused():
    import json

    meta = ModelMetadata(input_size=64, objects=_objects((0.25, -0.01)))
    d = json.loads(meta.to_json())
    assert d["schema_version"] == 3 and ModelMetadata.from_json(meta.to_json()) == meta
    assert json.loads(replace(meta, objects=_objects(())).to_json())["schema_version"] == 1
    for bad in ([1.5, 0.0], 0.25, None, "ab", [0.25, float("nan")]):
        d["objects"][0]["box_fit"] = bad
        with pytest.raises(MetadataError, match=r"object 1: box_fit must be .*fit-depth"):
            ModelMetadata.from_json(json.dumps(d))
    d["objects"][0].update(box_fit=[0.25, 0.0], outline=[])  # a refinement that could not run
    with pytest.raises(MetadataError, match="object 1: box_fit needs the object's outline"):
        ModelMetadata.from_json(json.dumps(d))
