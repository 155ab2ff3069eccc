"""Which objects get the paint check (`runtime.paint_check`), decided on validation crops.

Each asymmetric object whose mesh is a solid of revolution (`shape_spins(continuous_only=True)`)
is a candidate: its painted points and spins are computed from the BOP root's mesh, the check is
run on its validation crops, and it is kept only where it gains on both halves of the root (even
and odd image ids): at least `MIN_GAIN` points on the even ids and no loss on the odd. Its paint
is what tells the spins apart, and paint that says little (a capsule's, a ring's on validation)
does worse than the network.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from runtime.paint_check import resolve_batch

MIN_GAIN = 1.0  # ADD(-S) points on the even image ids


def with_paint(objects: tuple, root: Path) -> tuple:
    """`objects` with paint and spins from the meshes under BOP root `root` for each asymmetric
    object that has an axis of revolution; the others (and those `root` lacks) without."""
    import trimesh

    from poselectr.data.bop import BopReader
    from poselectr.data.shape_symmetry import mesh_spins, paint_points

    reader = BopReader(root)
    out = []
    for o in objects:
        o = replace(o, paint=(), spins=())
        if o.symmetric or o.obj_id not in reader.objects:
            out.append(o)
            continue
        mesh = trimesh.load(str(reader.model_path(o.obj_id)), process=False, force="mesh")
        mesh.apply_scale(0.001)  # BOP meshes are in mm
        spins = mesh_spins(mesh, continuous_only=True)
        if len(spins) and mesh.visual.kind != "vertex":
            print(f"warning: {o.name} is a solid of revolution, but its mesh has no vertex colours: no paint "
                  "check for it (texture images are not read)", file=sys.stderr)
        elif len(spins):
            paint = np.round(paint_points(mesh), 5)
            o = replace(o, paint=tuple(map(tuple, paint.tolist())),
                        spins=tuple(tuple(s.ravel().tolist()) for s in np.round(spins, 7)))
        out.append(o)
    return tuple(out)


def checked(records: list, batches, objects: tuple) -> list:
    """`records` (the `poselectr.evaluate.PoseRecord`s of `batches`, in order) with their
    rotations passed through the paint check of `objects`."""
    out, j = [], 0
    for b in batches:
        n = len(b["obj_id"])
        rows = records[j:j + n]
        j += n
        R, _ = resolve_batch(np.array([r.R_est for r in rows]), np.array([r.t_est for r in rows]),
                             b["obj_id"], b["image"], b["K"], b["box"], objects)
        out.extend(replace(r, R_est=R[i]) for i, r in enumerate(rows))
    return out


def fit_objects(crops, records: list, objects: tuple, batch_size: int = 64) -> tuple[tuple, dict]:
    """(objects with the check kept only where it gains on both halves, {name: (even gain, odd
    gain)} of each candidate [points]).

    Args:
        crops: the `poselectr.evaluate.EvaluationSet` the `records` were predicted on.
        records: its poses, as the decoders give them before the paint check.
        objects: from `with_paint`.
    """
    candidates = [o for o in objects if o.spins]
    if not candidates:
        return objects, {}
    after = checked(records, crops.batches(batch_size), objects)
    gains: dict[str, tuple[float, float]] = {}
    keep = set()
    for o in candidates:
        halves = []
        for parity in (0, 1):
            idx = [i for i, r in enumerate(records) if r.obj_id == o.obj_id and r.im_id % 2 == parity]
            if not idx:
                halves.append(float("nan"))
                continue
            a = crops.score([records[i] for i in idx])["per_object"][o.name]["add_or_adds"]
            b = crops.score([after[i] for i in idx])["per_object"][o.name]["add_or_adds"]
            halves.append(b - a)
        gains[o.name] = (halves[0], halves[1])
        if halves[0] >= MIN_GAIN and halves[1] >= 0.0:
            keep.add(o.obj_id)
    return tuple(o if o.obj_id in keep else replace(o, paint=(), spins=()) for o in objects), gains
