"""Model size, cost and CPU latency: what `poselectr model-info` prints."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from poselectr.config import Config
from poselectr.models import build_model


@dataclass
class ModelProfile:
    parameters: int
    macs: int
    grid_before_distill: int
    graph_nodes: int
    latency_ms_median: float
    latency_ms_p90: float
    threads: int


def _geometry(model: torch.nn.Module) -> torch.Tensor | None:
    """A (1, 3) crop geometry (a box right of centre) for a model that reads it, else None."""
    head = getattr(model, "head", None)
    return torch.tensor([[0.2, -0.1, 0.25]]) if getattr(head, "geometry", None) is not None else None


def count_macs(model: torch.nn.Module, input_size: int) -> int:
    """Multiply-accumulates of one batch-1 forward (torch's FLOP counter / 2)."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, 3, input_size, input_size)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(x, torch.zeros(1, dtype=torch.long), _geometry(model))
    return counter.get_total_flops() // 2


def measure_latency(model: torch.nn.Module, input_size: int, runs: int = 50,
                    warmup: int = 10) -> np.ndarray:
    """Batch-1 forward latencies [ms] after warm-up, eager fp32."""
    x = torch.randn(1, 3, input_size, input_size)
    idx = torch.zeros(1, dtype=torch.long)
    geometry = _geometry(model)
    times = []
    with torch.inference_mode():
        for i in range(warmup + runs):
            start = time.perf_counter()
            model(x, idx, geometry)
            if i >= warmup:
                times.append((time.perf_counter() - start) * 1000.0)
    return np.array(times)


def profile_model(cfg: Config, threads: int = 2, runs: int = 50) -> ModelProfile:
    torch.set_num_threads(threads)
    model = build_model(cfg.model).eval()
    lat = measure_latency(model, cfg.model.input_size, runs=runs)
    side = cfg.model.grid_size()
    return ModelProfile(
        parameters=sum(p.numel() for p in model.parameters()),
        macs=count_macs(model, cfg.model.input_size),
        grid_before_distill=cfg.model.grid_size(before_distill=True),
        graph_nodes=side * side,
        latency_ms_median=float(np.median(lat)),
        latency_ms_p90=float(np.percentile(lat, 90)),
        threads=threads,
    )
