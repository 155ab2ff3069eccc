"""The model's own training step, without data: eager vs `torch.compile`, and the frozen prefix
with its BatchNorms folded or not (the edge preset, Lite0 with stem + 5 blocks frozen).

    python -m benchmarks.train_step [--threads 2] [--batch 32] [--steps 20] [--no-compile]

Random inputs (B, 3, 128, 128), channels-last as the trainer runs them, the squared output as the
loss, fused Adam; each mode is timed by the median of `--steps` steps after 5 warm-up steps (the
compiled step's first call, which compiles, is reported on its own). Run it on an otherwise idle
machine: it owns the cores it is given.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch


def _model(fold: bool):
    from poselectr.config import make_config
    from poselectr.models import build_model

    torch.manual_seed(0)
    model = build_model(make_config("edge", num_objects=9).model)
    model.backbone.freeze(5)
    model.backbone.fold_frozen = fold
    return model.to(memory_format=torch.channels_last).train()


def _median_ms(fn, steps: int) -> float:
    for _ in range(5):
        fn()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile row (~75 s to compile)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    x = torch.randn(a.batch, 3, 128, 128).contiguous(memory_format=torch.channels_last)
    idx = torch.randint(0, 9, (a.batch,))
    rows = []

    def step_of(model, forward):
        opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=1e-4, fused=True)

        def step():
            loss = forward(x, idx).float().pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return step

    for name, fold in (("eager, frozen BatchNorms as BatchNorms", False), ("eager, folded (the trainer)", True)):
        model = _model(fold)
        rows.append((name, _median_ms(step_of(model, model), a.steps)))
        backbone = model.backbone

        def prefix(b=backbone):
            with torch.no_grad():
                if b.fold_frozen:
                    return b._folded_prefix()(x)
                y = b.act(b._bn0(b._conv_stem(b._stem_pad(x))))
                for block in b._blocks[:b.frozen_blocks]:
                    y = block(y)
                return y
        rows.append((f"  its frozen prefix alone (forward, {'folded' if fold else 'BatchNorms'})",
                     _median_ms(prefix, a.steps)))
    if not a.no_compile:
        model = _model(True)
        step = step_of(model, torch.compile(model))
        t0 = time.perf_counter()
        step()
        print(f"torch.compile: first step (compiling) {time.perf_counter() - t0:.1f} s", flush=True)
        rows.append(("torch.compile (inductor), folded", _median_ms(step, a.steps)))
    print(f"\n| step ({a.batch} crops, {a.threads} threads) | median ms | crops/s |\n|---|---:|---:|")
    for name, ms in rows:
        rate = f"{a.batch / ms * 1e3:.1f}" if not name.startswith("  ") else "-"
        print(f"| {name} | {ms:.1f} | {rate} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
