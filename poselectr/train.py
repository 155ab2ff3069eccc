"""Training: the paper's recipe (Adam, lr halved each epoch, early stopping on validation ADD),
bf16 autocast + channels_last on CPU (AMX), atomic checkpoints, exact resume, optional DDP.

Exact resume: the sample order of epoch e is a permutation seeded by (seed, e), and every item's
jitter and augmentation is seeded by (seed, e, index) (the dataset's `seed` + `set_epoch`), so a
run resumed from any checkpoint - end of epoch or mid-epoch - sees the very batches an
uninterrupted run would.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from poselectr.checkpoint import atomic_write_bytes, load_checkpoint, save_checkpoint
from poselectr.config import DEFAULT_FREEZE, Config
from poselectr.ema import WeightAverage
from poselectr.evaluate import EvaluationSet, batch_crop_geometry, torch_predictor
from poselectr.losses import CoordinateLoss, point_matching_loss, pose_loss, stack_symmetries
from poselectr.models import build_model
from poselectr.models.coord_head import CoordinateHead, without_coordinate_head
from poselectr.warm_start import init_from_checkpoint
from runtime.errors import PoselectrError

log = logging.getLogger("poselectr.train")


class EpochOrder(Sampler[int]):
    """A permutation seeded by (seed, epoch), sharded for DDP, resumable from a batch offset."""

    def __init__(self, n: int, seed: int, batch_size: int, rank: int = 0, world: int = 1,
                 shuffle: bool = True) -> None:
        self.n, self.seed, self.batch_size, self.rank, self.world = n, seed, batch_size, rank, world
        self.shuffle = shuffle  # an online set is fresh scenes in any order: read it in order
        self.epoch = 0
        self.skip_batches = 0

    def order(self) -> np.ndarray:
        if not self.shuffle:
            perm = np.arange(self.n)
        else:
            perm = np.random.default_rng([self.seed, self.epoch, 7]).permutation(self.n)
        per_rank = len(perm) // self.world
        return perm[self.rank * per_rank:(self.rank + 1) * per_rank]

    def __iter__(self):
        return iter(self.order()[self.skip_batches * self.batch_size:].tolist())

    def __len__(self) -> int:
        return max(len(self.order()) - self.skip_batches * self.batch_size, 0)


@dataclass
class TrainResult:
    best_metric: float
    epochs_run: int
    history: list[dict]
    checkpoint: Path


def _dist_info() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def _init_distributed() -> None:
    if "RANK" in os.environ and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend=backend)


def train(cfg: Config, train_set, val_set, objects, points, out_dir: str | Path,
          resume: bool = False, threads: int | None = None, checkpoint_every: int = 0,
          time_budget_s: float = 0.0, progress: bool = True,
          backbone_weights: str | Path | None = None,
          symmetries: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
          camera_roll: tuple[float, float] | None = None) -> TrainResult:
    """Train `cfg` on `train_set`, validating on `val_set` after each epoch.

    Args:
        train_set: a `PoseCropDataset(train=True, seed=cfg.train.seed)` (or anything with
            `set_epoch` and item dicts of the same keys).
        val_set: a `PoseCropDataset(train=False)`.
        objects: the objects (runtime.metadata.ObjectInfo) in obj_index order.
        points: obj_id -> (m, 3) model points [m], for validation ADD(-S).
        out_dir: where `last.pt`, `best.pt`, `metrics.jsonl` and `curves.png` go.
        resume: continue from `out_dir/last.pt`.
        checkpoint_every: also checkpoint every N steps inside an epoch (0: end of epoch only).
        time_budget_s: stop cleanly (checkpoint written) once this much wall time is spent,
            counted over the whole run: a resumed run goes on with what its checkpoint left of
            it (the time after the checkpoint a kill lost is spent again), and returns at once
            when nothing is left.
        backbone_weights: ImageNet weights to start the backbone from: a torchvision ResNet
            state dict, or for EfficientNet-Lite0 its .pth ("default": the installed wheel's).
        camera_roll: (lo, hi) camera roll [deg] of the training views, recorded in the
            checkpoints (`poselectr.checkpoint.camera_roll_of`; None: unknown, e.g. real data).
        symmetries: obj_id -> (R (S, 3, 3), t (S, 3) [m]) symmetry transforms for the `pm` loss
            (`poselectr.symmetry.symmetry_transforms`); None: no object is symmetric.
    """
    _init_distributed()
    rank, world = _dist_info()
    tc = cfg.train
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(tc.seed)

    model = build_model(cfg.model)
    if tc.coord_weight > 0:
        side = 2 * cfg.model.grid_size(before_distill=True)
        if getattr(train_set, "coord_grid", 0) != side:
            raise PoselectrError(f"coord weight {tc.coord_weight} needs training crops with coordinate "
                                 f"targets on a {side}x{side} grid, which only online rendering gives "
                                 "(train with --online N), or pass --coord-weight 0")
        model.coord_head = CoordinateHead(cfg.model.dim, cfg.model.num_objects)
    fresh: list[str] = []  # tensors the warm start left at their initialisation
    if tc.init and not resume:
        fresh = init_from_checkpoint(model, cfg, tc.init)
    elif backbone_weights and not resume:
        load_backbone_weights(model, cfg, backbone_weights)
    freeze = tc.backbone_freeze if tc.backbone_freeze >= 0 else DEFAULT_FREEZE.get(cfg.model.backbone, 0)
    if freeze:
        if not hasattr(model.backbone, "freeze"):
            raise PoselectrError(f"--freeze applies to EfficientNet-Lite backbones, not {cfg.model.backbone}")
        model.backbone.freeze(freeze)
    if tc.channels_last:
        model = model.to(memory_format=torch.channels_last)
    loss_fn = coord_fn = None
    diam = {o.obj_id: o.diameter for o in objects}
    ids = [o.obj_id for o in objects]
    sym = {o: (symmetries or {}).get(o, (np.eye(3)[None], np.zeros((1, 3)))) for o in ids}
    if tc.coord_weight > 0:
        coord_fn = CoordinateLoss(*stack_symmetries(sym, ids), torch.tensor([diam[o] for o in ids]))
    if tc.loss.kind == "pm":
        loss_fn = point_matching_loss(points, sym, diam, ids, cfg.model.translation,
                                      project_rotation=tc.loss.project_rotation,
                                      eta_orthogonal=tc.loss.eta_orthogonal,
                                      eta_chordal=tc.loss.eta_chordal)
    last_path = out / "last.pt"
    ck = None
    if resume:
        if not last_path.is_file():
            raise PoselectrError(f"--resume: no checkpoint at {last_path}; start without --resume")
        ck = load_checkpoint(last_path)
        fresh = list(ck.get("fresh_params", []))
    opt = torch.optim.Adam(_param_groups(model, fresh, tc), lr=tc.lr, weight_decay=tc.weight_decay,
                           fused=True)  # fused: one kernel; the per-tensor loop cost ~10% of a CPU step
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=tc.lr_decay)
    start_epoch, start_step, history = 0, 0, []
    resumed_sums: dict | None = None
    spent_before = 0.0  # wall time [s] the run had spent before this process (resume)
    best, stale = -math.inf, 0
    if ck is not None:
        if ck["config_obj"].model != cfg.model:
            raise PoselectrError(f"{last_path} was trained with another model config; "
                                 "resume with the same preset/variant or a new --out")
        if ck["config_obj"].train.ema != tc.ema:
            raise PoselectrError(f"{last_path} was trained with --ema {ck['config_obj'].train.ema:g}; "
                                 "resume with it or a new --out")
        if ck["config_obj"].train.fresh_lr_mult != tc.fresh_lr_mult:
            raise PoselectrError(f"{last_path} was trained with --fresh-lr-mult "
                                 f"{ck['config_obj'].train.fresh_lr_mult:g}; resume with it or a new --out")
        if (ck["config_obj"].train.coord_weight > 0) != (tc.coord_weight > 0):
            raise PoselectrError(f"{last_path} was trained with --coord-weight "
                                 f"{ck['config_obj'].train.coord_weight:g}; resume with it or a new --out")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start_epoch, start_step = ck["epoch"], ck["step_in_epoch"]
        history, best, stale = ck["history"], ck["best_metric"], ck["stale_epochs"]
        resumed_sums = ck.get("epoch_sums") if start_step else None
        spent_before = float(ck.get("elapsed_s", 0.0))
        if "elapsed_s" not in ck and time_budget_s and rank == 0:
            log.info("%s predates time accounting: this resume gets the whole --time-budget again",
                     last_path)
        torch.set_rng_state(ck["torch_rng"])
        if rank == 0:
            log.info("resumed from %s at epoch %d step %d", last_path, start_epoch, start_step)
            # a kill after last.pt but before metrics.jsonl of an epoch end left the log short
            write_metrics(out / "metrics.jsonl", history)

    # after init/resume/freeze, so the average starts from the weights training starts from
    ema = WeightAverage(model, tc.ema) if tc.ema > 0 else None
    if ema is not None and resume:
        ema.load_state_dict(ck["ema"])
    ddp_model = model
    if world > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(model)

    from poselectr.data.dataset import worker_init_fn

    sampler = EpochOrder(len(train_set), tc.seed, tc.batch_size, rank, world,
                         shuffle=not getattr(train_set, "ordered", False))
    # Workers are re-created each epoch (not persistent) so they pick up set_epoch.
    loader = DataLoader(train_set, batch_size=tc.batch_size, sampler=sampler, drop_last=True,
                        num_workers=tc.num_workers, persistent_workers=False,
                        worker_init_fn=worker_init_fn,
                        # spawn, not fork: a worker forked from a process whose OpenCV thread
                        # pool has run deadlocks in its first cv2 call (seen under pytest).
                        multiprocessing_context="spawn" if tc.num_workers else None,
                        prefetch_factor=4 if tc.num_workers else None)
    steps_per_epoch = len(sampler.order()) // tc.batch_size
    if tc.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, tc.max_steps_per_epoch)
    if steps_per_epoch == 0:
        raise PoselectrError(f"training set of {len(train_set)} crops is smaller than one batch "
                             f"of {tc.batch_size}; lower --batch-size or add data")
    t_start = time.perf_counter()
    if time_budget_s and spent_before >= time_budget_s and start_epoch < tc.epochs:
        if rank == 0:
            log.info("the run already spent its time budget (%.0f of %.0f s) before this resume; "
                     "nothing to train (raise --time-budget to go on)", spent_before, time_budget_s)
        return TrainResult(best, start_epoch, history, last_path)

    def snapshot(epoch: int, step: int, sums: dict | None = None) -> dict:
        return {
            "epoch_sums": sums or {},
            "config": cfg.to_dict(), "model": model.state_dict(), "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(), "epoch": epoch, "step_in_epoch": step,
            "history": history, "best_metric": best, "stale_epochs": stale,
            "torch_rng": torch.get_rng_state(), "objects": [o.__dict__ for o in objects],
            **({"camera_roll": list(camera_roll)} if camera_roll is not None else {}),
            "elapsed_s": spent_before + time.perf_counter() - t_start, "fresh_params": fresh,
            **({"ema": ema.state_dict()} if ema is not None else {}),
        }

    epoch = start_epoch
    stopped_early = False
    for epoch in range(start_epoch, tc.epochs):
        sampler.epoch = epoch
        train_set.set_epoch(epoch)
        sampler.skip_batches = start_step if epoch == start_epoch else 0
        model.train()
        sums = {"loss": 0.0, "loss_rot": 0.0, "loss_trans": 0.0, "seen": 0, "time": 0.0}
        if loss_fn is not None and loss_fn.project_rotation:
            sums["loss_orth"] = 0.0
        if loss_fn is not None and loss_fn.eta_chordal > 0:
            sums["loss_chordal"] = 0.0
        if coord_fn is not None:
            sums["loss_coord"] = sums["loss_visible"] = 0.0
        if epoch == start_epoch and resumed_sums:
            sums.update(resumed_sums)  # the running means of the interrupted epoch go on
        seen, t_epoch = int(sums.pop("seen")), time.perf_counter() - sums.pop("time")
        step = sampler.skip_batches
        bar = _progress(progress and rank == 0, total=steps_per_epoch, initial=step,
                        desc=f"epoch {epoch + 1}/{tc.epochs}")
        over_budget = False
        for batch in loader:
            if step >= steps_per_epoch:
                break
            images = batch["image"]
            if tc.channels_last:
                images = images.contiguous(memory_format=torch.channels_last)
            geometry = batch_crop_geometry(batch) if cfg.model.crop_geometry else None
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=tc.bf16):
                if coord_fn is None:
                    pred = ddp_model(images, batch["obj_index"], geometry)
                else:
                    pred, dense = ddp_model(images, batch["obj_index"], geometry, with_coords=True)
            if loss_fn is None:
                loss, parts = pose_loss(pred.float(), batch["target"].float(),
                                        tc.loss.eta_rotation, tc.loss.eta_translation)
            else:
                loss, parts = loss_fn(pred, batch["target"], batch["R"], batch["t"], batch["obj_index"],
                                      batch["K"], batch["box"], tc.loss.eta_rotation,
                                      tc.loss.eta_translation)
            if coord_fn is not None:
                dense_loss, dense_parts = coord_fn(dense, batch["coords"], batch["coord_visible"],
                                                   batch["obj_index"])
                loss = loss + tc.coord_weight * dense_loss
                parts = {**parts, **dense_parts}
            if not torch.isfinite(loss):
                raise RuntimeError(f"loss became {loss.item()} at epoch {epoch + 1} step {step}; "
                                   "lower --lr")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update(model)
            step += 1
            seen += len(images)
            sums["loss"] += loss.item() * len(images)
            for k, v in parts.items():
                sums[k] += v.item() * len(images)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{sums['loss'] / seen:.4f}")
            over_budget = time_budget_s and spent_before + time.perf_counter() - t_start > time_budget_s
            if rank == 0 and ((checkpoint_every and step % checkpoint_every == 0) or over_budget):
                save_checkpoint(last_path, snapshot(epoch, step, {
                    **sums, "seen": seen, "time": time.perf_counter() - t_epoch}))
            if over_budget and step < steps_per_epoch:
                if bar is not None:
                    bar.close()
                log.info("time budget of %.0f s reached at epoch %d step %d; checkpoint saved",
                         time_budget_s, epoch + 1, step)
                return TrainResult(best, epoch, history, last_path)
            if over_budget:
                break  # the epoch is complete: validate it (it may be the best) before stopping
        if bar is not None:
            bar.close()
        sched.step()
        train_time = time.perf_counter() - t_epoch
        val = validate(ema.module if ema is not None else model, val_set, objects, points, cfg) \
            if rank == 0 else {}
        entry = {
            "epoch": epoch + 1, "lr": opt.param_groups[0]["lr"] / tc.lr_decay,
            **{k: v / max(seen, 1) for k, v in sums.items()},
            "crops_per_s": seen * world / max(train_time, 1e-9), "train_time_s": train_time,
            "val_add_or_adds": val.get("add_or_adds", float("nan")),
            "val_rot_err_deg": val.get("rot_err_deg_median", float("nan")),
            "val_trans_err_mm": val.get("trans_err_mm_median", float("nan")),
        }
        history.append(entry)
        improved = entry["val_add_or_adds"] > best
        if improved:
            best, stale = entry["val_add_or_adds"], 0
        else:
            stale += 1
        if rank == 0:
            # best.pt before last.pt: a kill between them redoes this epoch end on --resume; the
            # other order would leave best.pt without the epoch that last.pt counts as the best
            if improved:
                save_checkpoint(out / "best.pt", deployable(snapshot(epoch + 1, 0)))
            save_checkpoint(last_path, snapshot(epoch + 1, 0))
            write_metrics(out / "metrics.jsonl", history)
            plot_curves(history, out / "curves.png")
            log.info("epoch %d: loss %.4f, val ADD(-S) %.1f%%, %.0f crops/s", epoch + 1,
                     entry["loss"], entry["val_add_or_adds"], entry["crops_per_s"])
        if over_budget:
            if rank == 0:
                log.info("time budget of %.0f s reached at the end of epoch %d; checkpoint saved",
                         time_budget_s, epoch + 1)
            return TrainResult(best, len(history), history, last_path)
        if tc.early_stop_patience and stale >= tc.early_stop_patience:
            stopped_early = True
            break
    if world > 1:
        _check_ranks(model, sampler, world, rank)
    if rank == 0 and stopped_early:
        log.info("early stop: validation ADD(-S) did not improve for %d epochs", stale)
    return TrainResult(best, len(history), history, out / "best.pt")


def _param_groups(model, fresh: list[str], tc) -> list[dict]:
    """Adam's parameter groups: every trainable tensor at `tc.lr`, and those named in `fresh`
    (left at their initialisation by a warm start) at `tc.lr * tc.fresh_lr_mult` when that is not
    1. The base group comes first: the logged learning rate is its."""
    boost = set(fresh) if tc.fresh_lr_mult != 1.0 else set()
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = [{"params": [p for n, p in named if n not in boost]}]
    boosted = [p for n, p in named if n in boost]
    if boosted:
        groups.append({"params": boosted, "lr": tc.lr * tc.fresh_lr_mult})
    elif boost:
        log.warning("--fresh-lr-mult %g: the warm start left no trainable tensor fresh", tc.fresh_lr_mult)
    return groups


def load_backbone_weights(model, cfg: Config, weights: str | Path) -> None:
    """ImageNet weights into the backbone: "default" (the installed Lite0 wheel's, for
    EfficientNet-Lite0), a Lite0 .pth, or a torchvision ResNet state dict."""
    if cfg.model.backbone == "efficientnet_lite0":
        from poselectr.models.efficientnet import load_lite0_weights

        load_lite0_weights(model.backbone, None if str(weights) == "default" else weights)
        return
    if str(weights) == "default":
        raise PoselectrError(f"no default ImageNet weights for {cfg.model.backbone}; pass "
                             "--backbone-weights FILE (a torchvision state dict) or none")
    from poselectr.models.resnet import load_torchvision_weights

    load_torchvision_weights(model.backbone, weights)


def _check_ranks(model, sampler: EpochOrder, world: int, rank: int) -> None:
    """After a DDP run: every rank must hold the same weights (DDP averaged every gradient) and
    have read its own disjoint shard of the last epoch. A silent desync would ship rank 0's
    model as if it were trained on all the data; this fails the run instead."""
    dist = torch.distributed
    flat = torch.cat([p.detach().float().flatten() for p in model.parameters()])
    weights = [torch.empty_like(flat) for _ in range(world)]
    dist.all_gather(weights, flat)
    order = torch.as_tensor(sampler.order(), dtype=torch.int64)
    orders = [torch.empty_like(order) for _ in range(world)]
    dist.all_gather(orders, order)
    same = all(torch.equal(w, weights[0]) for w in weights)
    every = torch.cat(orders)
    disjoint = len(torch.unique(every)) == len(every)
    if not (same and disjoint):
        raise RuntimeError(f"DDP ranks disagree after training: identical weights {same}, "
                           f"disjoint data shards {disjoint}")
    if rank == 0:
        log.info("ddp: %d ranks hold identical weights; each read its own %d of %d crops per epoch",
                 world, len(order), sampler.n)


def write_metrics(path: Path, history: list[dict]) -> None:
    """metrics.jsonl, one line per epoch, rewritten whole from the checkpoint's history
    (atomically), so a killed and resumed run logs each epoch exactly once."""
    text = "".join(json.dumps(entry) + "\n" for entry in history)
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def deployable(snapshot: dict) -> dict:
    """A checkpoint without optimizer/RNG state: what eval, export and users need (1/3 the size);
    `last.pt` keeps everything for --resume. With --ema its weights are the average (the ones
    validated), not the raw ones."""
    keep = ("config", "model", "epoch", "history", "best_metric", "objects", "camera_roll")
    out = {k: snapshot[k] for k in keep if k in snapshot}
    if "ema" in snapshot:
        out["model"] = snapshot["ema"]["model"]
    out["model"] = without_coordinate_head(out["model"])  # training-only
    return out


def validate(model, dataset, objects, points, cfg: Config, batch_size: int = 64) -> dict:
    """Mean validation metrics (fp32, eval mode) over `dataset`; `model` is left in the mode
    it came in."""
    was_training = model.training
    val = EvaluationSet(dataset, tuple(objects), points, {}, cfg.model.translation, cfg.model.rotation)
    summary, _ = val.evaluate(torch_predictor(model), batch_size)
    model.train(was_training)
    return summary["mean"]


def plot_curves(history: list[dict], path: Path) -> None:
    """PNG of training loss and validation ADD(-S) per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=100)
    a.plot(ep, [h["loss"] for h in history], "o-", label="total")
    a.plot(ep, [h["loss_rot"] for h in history], ".--", label="rotation")
    a.plot(ep, [h["loss_trans"] for h in history], ".--", label="translation")
    a.set_yscale("log")
    a.set_xlabel("epoch")
    a.set_title("training loss")
    a.legend(fontsize=8)
    b.plot(ep, [h["val_add_or_adds"] for h in history], "o-", color="C3")
    b.set_ylim(0, 100)
    b.set_xlabel("epoch")
    b.set_title("validation ADD(-S) 0.1d [%]")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def _progress(enabled: bool, **kw):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(dynamic_ncols=True, mininterval=2.0, **kw)
