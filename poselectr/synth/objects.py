"""Object models for the synthetic engine: a built-in set made of trimesh primitives, and user meshes.

Every model is held in metres, centred as the BOP models are (the origin at the centre of its
axis-aligned box for the built-ins; user meshes keep their own origin, since that origin is what
their poses mean). Colours are per vertex, as in the BOP PLY files; the built-ins are subdivided
finely enough (4 mm edges) that a pattern painted per vertex stays crisp.

Symmetry is declared the BOP way: ``symmetries_continuous`` (an axis and an offset) and
``symmetries_discrete`` (4x4 transforms other than the identity). A built-in marked symmetric is
painted with a pattern that shares that symmetry, otherwise its labels would contradict its looks;
the non-symmetric ones carry patterns that break every rotation symmetry of their shape.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from poselectr.synth import paint
from runtime.errors import PoselectrError

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")


@dataclass
class ObjectModel:
    """A coloured triangle mesh in metres with its BOP symmetry annotation.

    Attributes:
        name: short human-readable name.
        vertices: (V, 3) float32 vertex positions [m].
        faces: (F, 3) int32 vertex indices.
        colors: (V, 3) uint8 RGB vertex colours.
        normals: (V, 3) float32 unit vertex normals.
        symmetries_continuous: BOP-style list of {"axis": (3,), "offset": (3,) [m]}.
        symmetries_discrete: list of (4, 4) transforms, translation part [m].
        obj_id: the object's BOP id when it came from a BOP models folder; None takes its
            1-based position in the object list (`object_ids`).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    symmetries_continuous: list[dict[str, list[float]]] = field(default_factory=list)
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    obj_id: int | None = None

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_continuous or self.symmetries_discrete)

    @cached_property
    def diameter(self) -> float:
        """Largest distance between two vertices [m] (BOP's definition of the diameter)."""
        return mesh_diameter(self.vertices)

    def models_info(self) -> dict[str, object]:
        """This model's entry in BOP's models_info.json (millimetres, as BOP files are)."""
        lo = self.vertices.min(axis=0).astype(np.float64) * 1000.0
        hi = self.vertices.max(axis=0).astype(np.float64) * 1000.0
        info: dict[str, object] = {
            "diameter": round(self.diameter * 1000.0, 6),
            "min_x": round(lo[0], 6),
            "min_y": round(lo[1], 6),
            "min_z": round(lo[2], 6),
            "size_x": round(hi[0] - lo[0], 6),
            "size_y": round(hi[1] - lo[1], 6),
            "size_z": round(hi[2] - lo[2], 6),
        }
        if self.symmetries_continuous:
            info["symmetries_continuous"] = [
                {
                    "axis": [float(a) for a in s["axis"]],
                    "offset": [round(float(o) * 1000.0, 6) for o in s["offset"]],
                }
                for s in self.symmetries_continuous
            ]
        if self.symmetries_discrete:
            mats = []
            for m in self.symmetries_discrete:
                m = np.array(m, dtype=np.float64)
                m[:3, 3] *= 1000.0
                mats.append([round(float(v), 9) for v in m.reshape(-1)])
            info["symmetries_discrete"] = mats
        return info


def object_ids(models: list[ObjectModel]) -> list[int]:
    """The BOP id of each model: its own `obj_id`, else its 1-based position in the list.

    Raises:
        PoselectrError: two models would share an id.
    """
    ids = [m.obj_id if m.obj_id is not None else i for i, m in enumerate(models, start=1)]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise PoselectrError(f"object ids {dup} are used twice; render a BOP models folder alone "
                             f"(--builtin none) or give the meshes distinct ids")
    return ids


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two of the points [same unit as the points].

    The farthest pair always lies on the convex hull, so only hull vertices are compared; that
    keeps it exact and fast for meshes of any size.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) < 2:
        return 0.0
    try:
        from scipy.spatial import ConvexHull

        v = v[np.unique(ConvexHull(v).simplices)]
    except Exception:  # degenerate (flat) point sets have no 3D hull; compare all points
        pass
    best = 0.0
    for start in range(0, len(v), 2048):  # chunks bound the (n, n) distance matrix
        d = np.linalg.norm(v[start : start + 2048, None, :] - v[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float32."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 x area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.maximum(length, 1e-12)).astype(np.float32)


# ----------------------------------------------------------------------------------- painting

Painter = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _box(extents: tuple[float, float, float], center: tuple[float, float, float] = (0, 0, 0)):
    import trimesh

    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(center))


def _lathe(profile: list[tuple[float, float]], step: float = 0.004, sections: int = 64):
    """Surface of revolution about z of an (r, z) polyline [m], densified to `step` along it.

    Revolving keeps the triangles well shaped; trimesh's cylinder caps are fans of slivers that
    subdivision multiplies into tens of thousands of faces, which costs render time for nothing.
    """
    import trimesh

    pts = [np.asarray(profile[0], dtype=np.float64)]
    for a, b in zip(profile[:-1], profile[1:]):
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * (i / k) for i in range(1, k + 1))
    mesh = trimesh.creation.revolve(np.array(pts), sections=sections)
    mesh.merge_vertices()
    mesh.fix_normals()
    return mesh


def _shape(name: str):
    """The trimesh mesh of one built-in, before centring and subdivision (metres)."""
    import trimesh

    tf = trimesh.transformations
    if name == "block":
        return _box((0.10, 0.07, 0.05))
    if name == "can":
        return _lathe([(0, -0.06), (0.035, -0.06), (0.035, 0.06), (0, 0.06)])
    if name == "cone":
        return _lathe([(0, 0), (0.04, 0), (0, 0.08)])
    if name == "capsule":
        return trimesh.creation.capsule(height=0.05, radius=0.022, count=[32, 32])
    if name == "ring":
        return trimesh.creation.torus(major_radius=0.055, minor_radius=0.016, major_sections=64, minor_sections=24)
    if name == "ell":
        # An L from two overlapping boxes; the overlap is hidden inside, so no boolean is needed.
        return trimesh.util.concatenate(
            [_box((0.16, 0.04, 0.04), (0.0, 0.0, 0.0)), _box((0.04, 0.04, 0.08), (-0.06, 0.0, 0.04))]
        )
    if name == "mug":
        body = _lathe([(0, -0.05), (0.04, -0.05), (0.04, 0.05), (0, 0.05)])
        handle = trimesh.creation.torus(major_radius=0.028, minor_radius=0.007, major_sections=48, minor_sections=16)
        handle.apply_transform(tf.rotation_matrix(np.pi / 2, [1, 0, 0]))
        handle.apply_transform(tf.translation_matrix([0.04, 0.0, 0.0]))
        # Keep only the outer half of the handle torus (the inner half is inside the body).
        keep = handle.triangles_center[:, 0] > 0.038
        handle.update_faces(keep)
        handle.remove_unreferenced_vertices()
        return trimesh.util.concatenate([body, handle])
    if name == "pyramid":
        h = 0.07
        a = 0.05  # half base
        v = np.array([[-a, -a, 0], [a, -a, 0], [a, a, 0], [-a, a, 0], [0, 0, h]], dtype=np.float64)
        f = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        m = trimesh.Trimesh(v, f, process=False)
        m.fix_normals()
        return m
    if name == "dumbbell":
        bar = _lathe([(0, -0.06), (0.012, -0.06), (0.012, 0.06), (0, 0.06)], sections=32)
        bar.apply_transform(tf.rotation_matrix(np.pi / 2, [0, 1, 0]))
        ends = [trimesh.creation.icosphere(subdivisions=3, radius=0.03) for _ in range(2)]
        ends[0].apply_translation([0.07, 0, 0])
        ends[1].apply_translation([-0.07, 0, 0])
        return trimesh.util.concatenate([bar, *ends])
    raise KeyError(name)


_Z = {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}
_ROT_Z_180 = np.diag([-1.0, -1.0, 1.0, 1.0])

# name -> (painter, continuous symmetries, discrete symmetries); ids follow this order (1-based).
BUILTIN: dict[str, tuple[Painter, list[dict[str, list[float]]], list[np.ndarray]]] = {
    "block": (paint.block, [], []),
    "can": (paint.can, [_Z], []),
    "cone": (paint.cone, [_Z], []),
    "capsule": (paint.capsule, [], []),
    "ring": (paint.ring, [], []),
    "ell": (paint.ell, [], []),
    "mug": (paint.mug, [], []),
    "pyramid": (paint.pyramid, [], [_ROT_Z_180]),
    "dumbbell": (paint.dumbbell, [], []),
}


def _subdivide(mesh, max_edge: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Subdivided vertices and faces, and the offset that centres the mesh on its box centre."""
    import trimesh

    lo, hi = mesh.bounds
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge, max_iter=12)
    return v, f, -(lo + hi) / 2


def builtin_object(name: str, max_edge: float = 0.005) -> ObjectModel:
    """One built-in object, in metres, centred at its box centre.

    Args:
        name: a key of `BUILTIN`.
        max_edge: subdivision edge length [m]; smaller keeps painted patterns crisper.
    """
    if name not in BUILTIN:
        raise PoselectrError(f"unknown built-in object {name!r}; choose from {', '.join(BUILTIN)}")
    painter, cont, disc = BUILTIN[name]
    v, f, offset = _subdivide(_shape(name), max_edge)
    n = vertex_normals(v, f)
    # Painters work in the coordinates the shape was built in, so their thresholds read simply.
    colors = painter(v, n.astype(np.float64))
    return ObjectModel(
        name=name,
        vertices=(v + offset).astype(np.float32),
        faces=f.astype(np.int32),
        colors=colors,
        normals=n,
        symmetries_continuous=[dict(s) for s in cont],
        symmetries_discrete=[np.array(m) for m in disc],
    )


def builtin_objects(names: list[str] | None = None) -> list[ObjectModel]:
    """The built-in set (all of it when `names` is None), in `BUILTIN` order."""
    names = list(BUILTIN) if names is None else names
    return [builtin_object(n) for n in names]


def load_user_mesh(path: Path, unit: str = "mm", seed: int = 0) -> ObjectModel:
    """Read a user mesh (.ply/.obj/...) into an ObjectModel in metres.

    Vertex colours are kept; a textured mesh is sampled to vertex colours; a mesh with neither
    gets a random two-colour noise pattern so its rotation is still visible. The mesh keeps its
    own origin: that origin is what its poses mean. Users' meshes are taken as non-symmetric.

    Args:
        path: mesh file.
        unit: "mm" or "m", the unit the file's coordinates are in.
        seed: seeds the fallback pattern.
    """
    import trimesh

    if unit not in ("mm", "m"):
        raise PoselectrError(f"--models-unit must be mm or m, got {unit!r}")
    try:
        loaded = trimesh.load(str(path), process=False, force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise PoselectrError(f"cannot read mesh {path}: {e}; export it as .ply or .obj") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise PoselectrError(f"{path} holds no triangles; export the object as a triangle mesh")
    v = np.asarray(loaded.vertices, dtype=np.float64) * (0.001 if unit == "mm" else 1.0)
    f = np.asarray(loaded.faces, dtype=np.int64)
    d = mesh_diameter(v)
    if not 0.005 <= d <= 5.0:
        other = "m" if unit == "mm" else "mm"
        raise PoselectrError(
            f"{path} is {d:.4g} m across with --models-unit {unit}; objects should be 5 mm - 5 m: "
            f"is the file in {other}? pass --models-unit {other}"
        )
    colors = None
    visual = loaded.visual
    try:
        if visual.kind == "texture":
            visual = visual.to_color()
        if visual.kind in ("vertex", "face"):  # face colours are spread to the vertices
            colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    except Exception:  # a broken texture reference should not stop rendering the shape
        colors = None
    if colors is None or len(colors) != len(v) or np.ptp(colors.astype(int)) == 0:
        rng = np.random.default_rng(seed)
        a, b = rng.integers(30, 226, size=(2, 3))
        w = 0.5 + 0.5 * paint.smooth_noise(v, max(d / 4, 1e-3), seed)
        colors = paint.finish(paint.mix(a.astype(float), b.astype(float), w))
    return ObjectModel(
        name=path.stem,
        vertices=v.astype(np.float32),
        faces=f.astype(np.int32),
        colors=colors,
        normals=vertex_normals(v, f),
    )


def load_user_meshes(folder: Path, unit: str = "mm") -> list[ObjectModel]:
    """All meshes in `folder`, sorted by file name (that order gives their object ids)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PoselectrError(f"--models {folder} is not a folder; pass a folder of .ply/.obj meshes")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise PoselectrError(f"no meshes ({', '.join(MESH_SUFFIXES)}) in {folder}")
    return [load_user_mesh(p, unit, seed=i) for i, p in enumerate(files)]


BOP_MODEL_NAME = re.compile(r"^obj_(\d{6})\.ply$")


def is_bop_models_folder(folder: Path) -> bool:
    """A BOP models folder: models_info.json beside obj_XXXXXX.ply files."""
    folder = Path(folder)
    return (folder / "models_info.json").is_file() and any(
        BOP_MODEL_NAME.match(p.name) for p in folder.iterdir())


def load_bop_models(folder: Path, names: dict[int, str] | None = None) -> list[ObjectModel]:
    """Every obj_XXXXXX.ply of a BOP models folder, with its BOP id and symmetries.

    The meshes are read in mm (BOP's unit) with their vertex colours; `models_info.json` gives
    the symmetries (LM-O's eggbox and glue carry discrete ones), so renders of these meshes are
    labelled as the real dataset is. Objects listed in models_info.json without a mesh, or the
    reverse, are an error: the two must agree.

    Args:
        folder: the models folder (e.g. lmo/models).
        names: obj_id -> name; default "obj_000001" style names.
    """
    import json

    from poselectr.data.bop import parse_symmetries

    folder = Path(folder)
    info_path = folder / "models_info.json"
    try:
        info = {int(k): v for k, v in json.loads(info_path.read_text()).items()}
    except (OSError, ValueError, AttributeError) as e:
        raise PoselectrError(f"cannot read {info_path} ({e}); a BOP models folder needs it") from e
    files = {int(BOP_MODEL_NAME.match(p.name).group(1)): p for p in folder.iterdir() if BOP_MODEL_NAME.match(p.name)}
    if sorted(files) != sorted(info):
        raise PoselectrError(f"{folder}: meshes {sorted(files)} and models_info.json ids {sorted(info)} "
                             f"disagree; every id needs both")
    models = []
    for i, obj_id in enumerate(sorted(files)):
        m = load_user_mesh(files[obj_id], "mm", seed=i)
        cont, disc = parse_symmetries(info[obj_id], info_path, obj_id)
        cont = [{"axis": a.tolist(), "offset": off.tolist()} for a, off in cont]
        m.name = (names or {}).get(obj_id, files[obj_id].stem)
        m.symmetries_continuous, m.symmetries_discrete, m.obj_id = cont, list(disc), obj_id
        models.append(m)
    return models


def occluder_shapes() -> list[ObjectModel]:
    """Unit-sized distractor shapes (about 1 m across, scaled per use) with random-looking paint."""
    import trimesh

    shapes = [
        trimesh.creation.box(extents=(1.0, 0.6, 0.4)),
        trimesh.creation.icosphere(subdivisions=3, radius=0.5),
        trimesh.creation.cylinder(radius=0.3, height=1.0, sections=32),
        trimesh.creation.capsule(height=0.6, radius=0.2, count=[16, 16]),
    ]
    out = []
    for i, m in enumerate(shapes):
        v, f, offset = _subdivide(m, 0.08)
        v = v + offset
        n = vertex_normals(v, f)
        rng = np.random.default_rng(100 + i)
        a, b = rng.integers(20, 236, size=(2, 3)).astype(float)
        w = 0.5 + 0.5 * np.sign(paint.smooth_noise(v, 0.5, 100 + i))
        out.append(ObjectModel(f"occluder{i}", v.astype(np.float32), f.astype(np.int32),
                               paint.finish(paint.mix(a, b, w)), n))
    return out
