"""Training throughput, old pipeline against new, side by side in one run (crops/s, 2 cores).

Each configuration runs the trainer's own step (DataLoader -> forward -> loss -> backward ->
Adam) for `--steps` steps after `--warmup`, in its own process, one after another, and the
table gives each one's crops/s and its ratio to today's pipeline measured in this same run:

* `png-resnet18`: today's shipped recipe: PNG frames decoded per crop (`PoseCropDataset`), the
  ResNet-18 edge backbone from scratch, bf16 autocast, the paper's loss.
* `png-lite0`: the same data path with the EfficientNet-Lite0 backbone (stem + 3 blocks frozen,
  as in the first backbone trial), fp32: the "same model" reference.
* `online-lite0`: online crops (`OnlineCropDataset`, 2 crops per rendered object), Lite0 with the
  stem + 5 blocks frozen, fp32, the point-matching loss: the shipped training configuration.
* `online-resnet18`: online crops with the ResNet-18 backbone (bf16).
* `online-lite0-4k`: `online-lite0` with every mesh decimated to 4,000 faces for rendering
  (`--online-max-faces 4000`): for scanned meshes such as LM-O's (12-46k faces each).
* `online-lite0-coord`: `online-lite0` with the training-only coordinate head (`--coord-weight
  1`): depth rendered and read back, per-cell targets, the head and its loss.
* `online-lite0-unfolded`, `online-lite0-coord-unfolded`: the same with the frozen prefix's
  BatchNorms run as BatchNorms (the trainer folds them into the convolutions since Dec 17).
* `online-lite0-coord-reuse3`: `online-lite0-coord` cutting 3 crops from each rendered object
  instead of 2 (`--online-reuse 3`).

Usage: python -m benchmarks.train_throughput --data data/synth [--steps 60] [--only NAME,...]
(run it on an otherwise idle machine: it owns both cores).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

CONFIGS = {
    "png-resnet18": dict(data="png", backbone="resnet18", freeze=0, bf16=True, loss="paper"),
    "png-lite0": dict(data="png", backbone="efficientnet_lite0", freeze=3, bf16=False, loss="paper"),
    "online-lite0": dict(data="online", backbone="efficientnet_lite0", freeze=5, bf16=False, loss="pm"),
    "online-resnet18": dict(data="online", backbone="resnet18", freeze=0, bf16=True, loss="pm"),
    "online-lite0-4k": dict(data="online", backbone="efficientnet_lite0", freeze=5, bf16=False, loss="pm",
                            max_faces=4000),
    "online-lite0-coord": dict(data="online", backbone="efficientnet_lite0", freeze=5, bf16=False, loss="pm",
                               coord=True),
    "online-lite0-unfolded": dict(data="online", backbone="efficientnet_lite0", freeze=5, bf16=False,
                                  loss="pm", fold=False),
    "online-lite0-coord-unfolded": dict(data="online", backbone="efficientnet_lite0", freeze=5, bf16=False,
                                        loss="pm", coord=True, fold=False),
    "online-lite0-coord-reuse3": dict(data="online", backbone="efficientnet_lite0", freeze=5, bf16=False,
                                      loss="pm", coord=True, reuse=3),
}


def measure(root: str, name: str, steps: int, warmup: int, workers: int, threads: int) -> dict:
    """Run one configuration in this process; returns its figures."""
    import numpy as np
    import torch
    from torch.utils.data import DataLoader

    from poselectr.config import make_config
    from poselectr.data.bop import BopReader
    from poselectr.data.dataset import PoseCropDataset, worker_init_fn
    from poselectr.data.online import OnlineCropDataset, dataset_meshes, scene_distribution
    from poselectr.losses import CoordinateLoss, point_matching_loss, pose_loss, stack_symmetries
    from poselectr.models import build_model
    from poselectr.models.coord_head import CoordinateHead
    from poselectr.symmetry import symmetry_transforms

    c = CONFIGS[name]
    torch.set_num_threads(threads)
    reader = BopReader(root)
    ids = reader.obj_ids
    cfg = make_config("edge", backbone=c["backbone"], num_objects=len(ids))
    bs = cfg.train.batch_size
    n = (steps + warmup + 2) * bs
    if c["data"] == "png":
        ds = PoseCropDataset(reader, "train", input_size=128, train=True, object_list=ids, seed=0)
    else:
        mesh_ids, meshes = dataset_meshes(root)
        if c.get("max_faces"):
            from poselectr.synth.decimate import decimate

            meshes = [decimate(mesh, c["max_faces"]) for mesh in meshes]
        params, K, w, h, k = scene_distribution(root)
        coord_grid = 2 * cfg.model.grid_size(before_distill=True) if c.get("coord") else 0
        ds = OnlineCropDataset(meshes, mesh_ids, length=n, K=K, width=w, height=h,
                               objects_per_image=k, scene=params, crops_per_object=c.get("reuse", 2),
                               coord_grid=coord_grid, seed=0)
    loader = DataLoader(ds, batch_size=bs, shuffle=c["data"] == "png", drop_last=True,
                        num_workers=workers, worker_init_fn=worker_init_fn,
                        multiprocessing_context="spawn" if workers else None,
                        prefetch_factor=4 if workers else None)
    model = build_model(cfg.model)
    if c.get("coord"):
        model.coord_head = CoordinateHead(cfg.model.dim, cfg.model.num_objects)
    if c["freeze"]:
        model.backbone.freeze(c["freeze"])
        model.backbone.fold_frozen = c.get("fold", True)
    model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-4, fused=True)
    objects = tuple(reader.objects[i].info() for i in ids)
    sym = {o: symmetry_transforms(reader.objects[o].symmetries_continuous, reader.objects[o].symmetries_discrete)
           for o in ids}
    diam = {o.obj_id: o.diameter for o in objects}
    pm = point_matching_loss({i: reader.model_points(i, n=1000) for i in ids}, sym, diam, ids,
                             cfg.model.translation)
    coord_fn = (CoordinateLoss(*stack_symmetries(sym, ids), torch.tensor([diam[o] for o in ids]))
                if c.get("coord") else None)
    model.train()
    t0, data_wait, done = None, 0.0, 0
    it = iter(loader)
    for step in range(steps + warmup):
        if step == warmup:
            t0, data_wait = time.perf_counter(), 0.0
        tw = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        data_wait += time.perf_counter() - tw
        x = batch["image"].contiguous(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=c["bf16"]):
            if coord_fn is None:
                pred = model(x, batch["obj_index"])
            else:
                pred, dense = model(x, batch["obj_index"], with_coords=True)
        if c["loss"] == "pm":
            loss, _ = pm(pred, batch["target"], batch["R"], batch["t"], batch["obj_index"], batch["K"],
                         batch["box"])
        else:
            loss, _ = pose_loss(pred.float(), batch["target"])
        if coord_fn is not None:
            loss = loss + coord_fn(dense, batch["coords"], batch["coord_visible"], batch["obj_index"])[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= warmup:
            done += len(x)
    dt = time.perf_counter() - t0
    return {"name": name, "crops_per_s": done / dt, "data_wait_share": data_wait / dt,
            "steps": steps, "batch": bs, "workers": workers, "threads": threads,
            "loss_finite": bool(np.isfinite(loss.item()))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="a BOP root with a train split and its meshes")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--warmup", type=int, default=8)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--only", default=",".join(CONFIGS))
    p.add_argument("--json", default=None, help="also write the rows here")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print(json.dumps(measure(a.data, a.child, a.steps, a.warmup, a.workers, a.threads)))
        return 0
    rows = []
    for name in a.only.split(","):
        cmd = [sys.executable, "-m", "benchmarks.train_throughput", "--data", a.data, "--child", name,
               "--steps", str(a.steps), "--warmup", str(a.warmup), "--workers", str(a.workers),
               "--threads", str(a.threads)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            print(out.stderr[-2000:], file=sys.stderr)
            return 1
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{name}: {rows[-1]['crops_per_s']:.1f} crops/s", file=sys.stderr, flush=True)
    base = next((r["crops_per_s"] for r in rows if r["name"] == "png-resnet18"), rows[0]["crops_per_s"])
    lite = next((r["crops_per_s"] for r in rows if r["name"] == "png-lite0"), None)
    print("| configuration | crops/s | vs png-resnet18 | vs png-lite0 | data wait |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        vs_lite = f"{r['crops_per_s'] / lite:.2f}x" if lite else "-"
        print(f"| {r['name']} | {r['crops_per_s']:.1f} | {r['crops_per_s'] / base:.2f}x | {vs_lite} | "
              f"{100 * r['data_wait_share']:.0f}% |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
