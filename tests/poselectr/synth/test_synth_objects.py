"""Built-in objects: distinct, sized like LINEMOD's, painted consistently with their declared symmetry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from poselectr.synth.bop_writer import write_ply
from poselectr.synth.objects import BUILTIN, builtin_objects, load_user_mesh, mesh_diameter


@pytest.fixture(scope="module")
def objects():
    return builtin_objects()


def _rot(axis: int, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _mismatch(obj, R: np.ndarray) -> tuple[float, float]:
    """(fraction of vertices whose rotated position is off the surface, colour mismatch fraction)."""
    v = obj.vertices.astype(np.float64)
    tree = cKDTree(v)
    d, idx = tree.query(v @ R.T)
    on = d < 0.004  # within the 5 mm subdivision: the rotated point lands on the mesh
    colour_diff = np.abs(obj.colors[idx].astype(int) - obj.colors.astype(int)).max(axis=1) > 40
    return float(np.mean(~on)), float(np.mean(colour_diff[on])) if on.any() else 1.0


def test_builtin_set_is_distinct_and_sized(objects) -> None:
    assert len(objects) >= 8
    assert len({o.name for o in objects}) == len(objects)
    for o in objects:
        assert 0.06 <= o.diameter <= 0.2 + 1e-6, (o.name, o.diameter)
        assert np.allclose((o.vertices.min(0) + o.vertices.max(0)) / 2, 0, atol=1e-6)  # BOP-style centring
        assert len(o.colors) == len(o.vertices) == len(o.normals)
        assert np.allclose(np.linalg.norm(o.normals, axis=1), 1, atol=1e-4)
    dominant = {tuple((o.colors.astype(int).mean(0) // 32).tolist()) for o in objects}
    assert len(dominant) >= 6  # distinct looks, not one colour for all
    assert sum(o.symmetric for o in objects) >= 2


def test_symmetric_paint_keeps_the_declared_symmetry(objects) -> None:
    rng = np.random.default_rng(0)
    for o in objects:
        for s in o.symmetries_continuous:
            assert s["axis"] == [0.0, 0.0, 1.0]
            for ang in rng.uniform(0, 360, size=4):
                off, bad = _mismatch(o, _rot(2, ang))
                assert off < 0.01 and bad < 0.02, (o.name, ang, off, bad)
        for m in o.symmetries_discrete:
            off, bad = _mismatch(o, np.asarray(m)[:3, :3])
            assert off < 0.01 and bad < 0.02, (o.name, off, bad)


def test_non_symmetric_objects_show_their_rotation(objects) -> None:
    """Every half/quarter turn moves the shape or visibly changes the paint."""
    for o in objects:
        if o.symmetric:
            continue
        for axis, deg in ((0, 180), (1, 180), (2, 180), (2, 90), (0, 90), (1, 90)):
            off, bad = _mismatch(o, _rot(axis, deg))
            assert off > 0.05 or bad > 0.05, (o.name, axis, deg, off, bad)


def test_declared_symmetric_pyramid_is_not_4_fold(objects) -> None:
    pyr = next(o for o in objects if o.name == "pyramid")
    _, bad = _mismatch(pyr, _rot(2, 90))
    assert bad > 0.3  # A B A B faces: a quarter turn swaps the colours, so only 180 deg is declared


def test_ply_round_trip_keeps_mm_and_colours(tmp_path: Path, objects) -> None:
    import trimesh

    o = objects[0]
    path = tmp_path / "obj.ply"
    write_ply(path, o)
    mesh = trimesh.load(path, process=False)
    assert np.allclose(np.asarray(mesh.vertices) / 1000.0, o.vertices, atol=1e-6)
    assert np.array_equal(np.asarray(mesh.visual.vertex_colors)[:, :3], o.colors)
    assert np.array_equal(np.asarray(mesh.faces), o.faces)
    again = load_user_mesh(path, unit="mm")
    assert np.array_equal(again.colors, o.colors) and again.diameter == pytest.approx(o.diameter, rel=1e-6)


def _read_ply_by_header(path: Path) -> tuple[list[str], dict[str, np.ndarray]]:
    """A binary PLY read as bop_toolkit's load_ply does: each element's properties in header
    order (names and types from the header, a face list as its count and 3 indices)."""
    types = {"float": "<f4", "double": "<f8", "int": "<i4", "uint": "<u4", "uchar": "u1"}
    header, _, body = path.read_bytes().partition(b"end_header\n")
    lines = header.decode("ascii").splitlines()
    elements: list[tuple[str, int, list]] = []
    for words in (line.split() for line in lines):
        if words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[:2] == ["property", "list"]:
            count, index = types[words[2]], types[words[3]]
            elements[-1][2].extend([("n", count)] + [(f"i{k}", index) for k in range(3)])
        elif words[0] == "property":
            elements[-1][2].append((words[2], types[words[1]]))
    out, offset = {}, 0
    for name, count, props in elements:
        out[name] = np.frombuffer(body, np.dtype(props), count, offset)
        offset += np.dtype(props).itemsize * count
    assert offset == len(body)
    return lines, out


def test_ply_is_what_bop_readers_expect(tmp_path: Path, objects) -> None:
    # binary, mm, the model's own normals (what the renderer shades with), colours, triangles
    o = objects[1]
    path = tmp_path / "obj.ply"
    write_ply(path, o)
    lines, el = _read_ply_by_header(path)
    assert lines[1] == "format binary_little_endian 1.0"
    assert f"comment poselectr synth object {o.name}, units: mm" in lines
    v, f = el["vertex"], el["face"]
    assert v.dtype.names[:9] == ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue")
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1),
                                  (o.vertices.astype(np.float64) * 1000.0).astype(np.float32))
    np.testing.assert_array_equal(np.stack([v["nx"], v["ny"], v["nz"]], 1), o.normals)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], 1), o.colors)
    assert (f["n"] == 3).all()
    np.testing.assert_array_equal(np.stack([f["i0"], f["i1"], f["i2"]], 1), o.faces)


def test_mesh_diameter_is_the_farthest_pair() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3))
    brute = max(np.linalg.norm(a - b) for a in pts for b in pts)
    assert mesh_diameter(pts) == pytest.approx(brute)
    assert set(BUILTIN) >= {"can", "cone", "pyramid"}
