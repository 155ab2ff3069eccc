"""Coordinate-head targets: each cell holds the model point the crop shows there, under the true
pose, and the fraction of the cell the visible object covers."""

import numpy as np
import pytest

from poselectr.data import online
from poselectr.data.coordinates import crop_model_coordinates
from poselectr.data.online import OnlineCropDataset
from poselectr.synth.generate import scaled_linemod_k
from poselectr.synth.objects import builtin_objects
from poselectr.synth.scenes import SceneParams
from runtime.geometry import project_points
from runtime.preprocess import crop

K = np.array(scaled_linemod_k(320, 240))
GRID = 16


@pytest.fixture
def black_dataset(monkeypatch):
    # black backgrounds, one object, no occluders: the crop's lit pixels are the visible object
    monkeypatch.setattr(online, "scene_background", lambda rng, w, h, params: np.zeros((h, w, 3), np.uint8))
    return OnlineCropDataset(builtin_objects(["block", "mug"]), [1, 2], length=6, K=K, width=320,
                             height=240, objects_per_image=1, augment=False, occluders=False,
                             scene=SceneParams(occluder_prob=0.0, sensor=False), coord_grid=GRID, seed=2)


def test_coordinates_project_back_into_their_cells(black_dataset):
    for i in range(4):
        item = black_dataset[i]
        coords, visible = item["coords"].numpy(), item["coord_visible"].numpy()
        R, t = item["R"].numpy().astype(np.float64), item["t"].numpy().astype(np.float64)
        cx, cy, side = item["box"].numpy().astype(np.float64)
        full = visible == 1.0
        assert full.sum() >= 10
        rows, cols = np.nonzero(full)
        uv = project_points(coords[:, rows, cols].T.astype(np.float64), R, t, K)
        # frame pixels -> cell units of the crop: the mean point of a cell projects into it
        cell = np.stack([(uv[:, 0] - (cx - side / 2)) / side * GRID,
                         (uv[:, 1] - (cy - side / 2)) / side * GRID], axis=1)
        centre = np.stack([cols + 0.5, rows + 0.5], axis=1)
        assert np.abs(cell - centre).max() < 0.6, np.abs(cell - centre).max()
        # and every point lies on the object: inside its model box
        mesh = black_dataset.meshes[int(item["obj_index"])]
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        pts = coords[:, visible > 0].T
        assert np.all(pts >= lo - 1e-3) and np.all(pts <= hi + 1e-3)


def test_visible_fraction_is_where_the_crop_shows_the_object(black_dataset):
    for i in range(4):
        item = black_dataset[i]
        visible = item["coord_visible"].numpy()
        lit = crop(black_dataset._scene["rgb"], item["box"].numpy().astype(np.float64), 128).max(-1) > 0
        lit_cells = lit.reshape(GRID, 8, GRID, 8).mean(axis=(1, 3))
        assert np.abs(lit_cells - visible).mean() < 0.05
        assert np.all(item["coords"].numpy()[:, visible == 0] == 0)


def test_other_instances_and_the_frame_border_are_not_the_object():
    depth = np.full((10, 10), 0.5)
    ids = np.zeros((10, 10), np.uint8)
    ids[:, :5] = 1
    ids[:, 5:] = 2
    Kc = np.array([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    # a crop twice the frame, centred on it (pixel centres 0..9 span [-0.5, 9.5]): its outer ring
    # of cells lies outside the frame
    coords, visible = crop_model_coordinates(depth, ids, 1, Kc, np.eye(3), np.zeros(3),
                                             np.array([4.5, 4.5, 20.0]), grid=4, samples=5)
    np.testing.assert_allclose(visible, [[0, 0, 0, 0], [0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]])
    assert np.all(coords[2, visible > 0] == 0.5) and np.all(coords[0, visible > 0] < 0)


def test_without_coord_grid_no_depth_is_read():
    ds = OnlineCropDataset(builtin_objects(["block"]), [1], length=2, K=K, width=320, height=240,
                           objects_per_image=1, augment=False)
    item = ds[0]
    assert "coords" not in item and ds._scene["depth"] is None
