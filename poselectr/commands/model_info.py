"""`poselectr model-info`: parameters, MACs, grid and graph sizes, batch-1 CPU latency."""

from __future__ import annotations

import argparse

HELP = "print a preset's parameters, MACs, feature-grid/graph sizes and CPU latency"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from poselectr.config import PRESETS, VARIANTS

    p.add_argument("--preset", default="edge", choices=sorted(PRESETS))
    p.add_argument("--variant", default="full", choices=sorted(VARIANTS))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=50, help="timed forward passes (after warm-up)")


def run(args: argparse.Namespace) -> int:
    from poselectr.config import make_config
    from poselectr.model_cost import profile_model

    cfg = make_config(args.preset, args.variant)
    prof = profile_model(cfg, threads=args.threads, runs=args.runs)
    m = cfg.model
    side = m.grid_size()
    print(f"preset {cfg.preset}  variant {cfg.variant}")
    cut = f"{m.backbone_stages} stages, " if m.backbone.startswith("resnet") else ""
    print(f"  backbone        {m.backbone} ({cut}output stride {m.output_stride}), input "
          f"{m.input_size}x{m.input_size}; {m.rotation} rotation, {m.translation} translation")
    print(f"  attention       {m.attention_blocks if m.attention else 0} blocks x {m.dim} wide, "
          f"{m.heads} heads, {m.normalizer}; distilling {'on' if m.distill else 'off'}")
    print(f"  feature grid    {prof.grid_before_distill}x{prof.grid_before_distill} tokens -> "
          f"graph {side}x{side} = {prof.graph_nodes} nodes")
    print(f"  graph block     {m.graph_layers} x {m.graph_basis} order {m.graph_order}")
    print(f"  parameters      {prof.parameters / 1e6:.2f} M")
    print(f"  MACs            {prof.macs / 1e9:.3f} G (batch 1)")
    print(f"  CPU latency     {prof.latency_ms_median:.2f} ms median, {prof.latency_ms_p90:.2f} ms "
          f"p90 (batch 1, eager fp32, {prof.threads} threads, {args.runs} runs)")
    return 0
