"""Is a model's depth error in its head or in its features? Heads refitted on frozen features.

Depth is the largest error left in the edge model (docs/RESULTS.md). If the graph-node features
carry a finer depth than the pose head reads out of them (the head is small, and its loss shares
it with the rotation), a bigger head, or the same head trained for depth alone, reads it better
from the same features; if not, the limit is in the features, and only training the network
(or a better one) can move it.

This caches the checkpoint's graph-node features (B, N*D: what the head reads) for `--crops`
freshly rendered training crops (the trainer's online data, with its box jitter and colour
augmentation, seed `--seed`) and for the validation crops of `--data`/`--split` (nominal boxes),
then fits on the training features only and scores the relative depth error
median |z_est / z_gt - 1| [%] on the validation crops:

- the checkpoint's own head, as trained;
- depth-only heads from scratch (LayerNorm, MLP, one log-depth output per object; L1 on log z);
- the checkpoint's head itself, fine-tuned on log z alone.

The relative error in z equals that in the SITE depth code (z = code * f * unit / crop side), so
no camera is needed. Held-out crops only: the default split is the validation scenes of an
online-trained model, never `test`.

    python -m benchmarks.depth_probe --checkpoint poselectr/assets/edge.pt --data data/synth \\
        [--crops 16000] [--epochs 30]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def relative_depth_error(code: np.ndarray, target: np.ndarray) -> float:
    """Median |z_est / z_gt - 1| [%] of (N,) predicted and true SITE depth codes."""
    return float(100.0 * np.median(np.abs(np.asarray(code, np.float64) / np.asarray(target, np.float64) - 1.0)))


def cache_features(model, loader, tag: str) -> dict[str, np.ndarray]:
    """Node features (N, nodes*dim) float16, the 12 targets, object indices and the model's own
    12 outputs of every crop of `loader`."""
    import torch

    out: dict[str, list] = {"F": [], "T": [], "O": [], "H": []}
    t0, n = time.time(), 0
    for b in loader:
        with torch.no_grad():
            f = model.features(b["image"])
            y = model.head(f, b["obj_index"])
        out["F"].append(f.reshape(len(f), -1).half().numpy())
        out["T"].append(b["target"].numpy())
        out["O"].append(b["obj_index"].numpy())
        out["H"].append(y.numpy())
        n += len(f)
        if len(out["F"]) % 20 == 0:
            print(f"  {tag}: {n} crops, {n / (time.time() - t0):.0f} crops/s", file=sys.stderr, flush=True)
    return {k: np.concatenate(v) for k, v in out.items()}


def fit_depth(head, forward, train: dict, val: dict, *, epochs: int, lr: float, label: str,
              batch: int = 128) -> float:
    """Fit `head` (called through `forward(head, features, obj_index) -> log z code`) with L1 on
    the log depth code; print train/val relative depth errors every 5 epochs.

    Returns:
        The validation crops' relative depth error [%] after the last epoch.
    """
    import torch

    Ft, Ot = torch.from_numpy(train["F"].astype(np.float32)), torch.from_numpy(train["O"])
    Tt = torch.from_numpy(train["T"])
    Fv, Ov = torch.from_numpy(val["F"].astype(np.float32)), torch.from_numpy(val["O"])
    steps = max(1, len(Ft) // batch)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=epochs * steps)
    log_t = torch.log(Tt[:, 11])
    probe = slice(0, min(3000, len(Ft)))
    for ep in range(epochs):
        head.train()
        perm = torch.randperm(len(Ft))
        for i in range(steps):
            j = perm[i * batch:(i + 1) * batch]
            loss = (forward(head, Ft[j], Ot[j]) - log_t[j]).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        if ep % 5 == 4 or ep == epochs - 1:
            head.eval()
            with torch.no_grad():
                zv = torch.exp(forward(head, Fv, Ov)).numpy()
                zt = torch.exp(forward(head, Ft[probe], Ot[probe])).numpy()
            err = relative_depth_error(zv, val["T"][:, 11])
            print(f"| {label} | {ep + 1} | {relative_depth_error(zt, train['T'][probe, 11]):.2f} | "
                  f"{err:.2f} |", flush=True)
    return err


def main(argv: list[str] | None = None) -> int:
    import torch
    from torch import nn

    from poselectr.checkpoint import model_from_checkpoint
    from poselectr.data.dataset import PoseCropDataset
    from poselectr.data.online import OnlineCropDataset, dataset_meshes, scene_distribution

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="BOP root made by `poselectr synth` (its meshes render the crops)")
    p.add_argument("--split", default="train",
                   help="validation crops (default: train, an online run's validation scenes)")
    p.add_argument("--crops", type=int, default=16000, help="rendered training crops to fit on")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=777, help="scene seed of the rendered crops (not a training seed)")
    p.add_argument("--widths", default="256x2,1024x2,1024x3", help="from-scratch heads, WIDTHxLAYERS")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    try:
        heads = [tuple(int(x) for x in spec.split("x")) for spec in a.widths.split(",")]
    except ValueError:
        p.error(f"--widths takes WIDTHxLAYERS items, comma-separated (256x2,1024x3), got {a.widths!r}")
    if a.epochs < 1 or a.crops < 1 or any(w < 1 or n < 1 for w, n in heads):
        p.error("--epochs, --crops and every WIDTHxLAYERS need positive numbers")
    torch.manual_seed(0)
    torch.set_num_threads(a.threads)

    model, cfg, ck = model_from_checkpoint(a.checkpoint)
    model.eval()
    m = cfg.model
    if m.crop_geometry:
        p.error(f"{a.checkpoint} reads the crop geometry (--crop-geometry); this probe refits heads on the "
                "node features alone, which would not compare")
    val_set = PoseCropDataset(a.data, a.split, input_size=m.input_size, train=False, translation=m.translation,
                              rotation=m.rotation, object_list=[o["obj_id"] for o in ck["objects"]])
    ids, meshes = dataset_meshes(a.data)
    params, K, w, h, per = scene_distribution(a.data)
    train_set = OnlineCropDataset(meshes, ids, length=a.crops, K=K, width=w, height=h, objects_per_image=per,
                                  scene=params, input_size=m.input_size, translation=m.translation,
                                  rotation=m.rotation, seed=a.seed)
    val = cache_features(model, torch.utils.data.DataLoader(val_set, batch_size=64, num_workers=1), "val")
    train = cache_features(model, torch.utils.data.DataLoader(train_set, batch_size=64, num_workers=2), "train")
    n_obj, nodes_dim = len(ck["objects"]), train["F"].shape[1]
    dim = m.dim

    print(f"{a.checkpoint}: {len(train['F'])} rendered training crops, {len(val['F'])} validation crops "
          f"({a.data}/{a.split})\n")
    print("| head | epochs | train crops: median abs z error [%] | validation crops [%] |")
    print("|---|---:|---:|---:|")
    print(f"| the checkpoint's head, as trained | - | {relative_depth_error(train['H'][:, 11], train['T'][:, 11]):.2f} "
          f"| {relative_depth_error(val['H'][:, 11], val['T'][:, 11]):.2f} |", flush=True)

    def scratch_forward(head, f, o):
        return head(f).gather(1, o[:, None])[:, 0]

    for width, layers in heads:
        mods: list[nn.Module] = [nn.Unflatten(1, (nodes_dim // dim, dim)), nn.LayerNorm(dim), nn.Flatten(1)]
        d = nodes_dim
        for _ in range(layers):
            mods += [nn.Linear(d, width), nn.GELU()]
            d = width
        head = nn.Sequential(*mods, nn.Linear(d, n_obj))
        fit_depth(head, scratch_forward, train, val, epochs=a.epochs, lr=1e-3, label=f"from scratch, {width}x{layers}")

    def own_forward(head, f, o):
        return torch.log(head(f.reshape(len(f), nodes_dim // dim, dim), o)[:, 11].clamp_min(1e-3))

    fit_depth(model.head, own_forward, train, val, epochs=max(1, a.epochs // 2), lr=1e-4,
              label="the checkpoint's head, fine-tuned on depth alone")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
