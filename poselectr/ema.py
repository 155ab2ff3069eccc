"""An exponential moving average of a model's weights (Polyak averaging), for validation and
the checkpoint users get.

A small-batch Adam step moves the weights along the noise of its 32 crops as much as along the
loss; the validation accuracy of consecutive epochs' weights jumps by points (the edge model's
stage 2 read 41.8% then 39.0% on one validation set). The average of the last thousand or so
steps' weights sits nearer the middle of the region the steps wander in. Training itself goes on
from the raw weights; only validation, `best.pt` and export see the average.
"""

from __future__ import annotations

import copy

import torch


class WeightAverage:
    """An EMA copy of a module: ``avg = d * avg + (1 - d) * weights`` after every step.

    The decay ramps up as ``min(decay, (1 + n) / (10 + n))`` (n counts the updates; TensorFlow's
    ExponentialMovingAverage with num_updates), so an average started from a fresh
    initialisation forgets it within a few dozen steps instead of a few thousand. The ramp is
    slow: 0.999 is reached only after ~9,000 updates, so a run of a few thousand steps averages
    over the last ~n / 9 of them (0.9975 and ~400 steps at n = 3,600). BatchNorm running
    statistics are averaged as weights are; integer buffers (BatchNorm's step counters) are
    copied.

    Args:
        model: the module being trained (deep-copied; the copy is kept in eval mode, without
            gradients).
        decay: the long-run decay per step in (0, 1); its horizon is about 1 / (1 - decay) steps.
    """

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must lie in (0, 1), got {decay}")
        self.decay = decay
        self.updates = 0
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    def current_decay(self) -> float:
        """The decay the next update uses."""
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """Move the average towards `model`'s current weights (call after each optimizer step)."""
        d = self.current_decay()
        ours, theirs = self.module.state_dict(), model.state_dict()
        floats_a, floats_b = [], []
        for k, a in ours.items():
            b = theirs[k].detach()
            if a.is_floating_point():
                floats_a.append(a)
                floats_b.append(b.to(a.dtype))
            else:
                a.copy_(b)
        if floats_a:
            torch._foreach_lerp_(floats_a, floats_b, 1.0 - d)
        self.updates += 1

    def state_dict(self) -> dict:
        """For `last.pt`: the averaged weights and the update count."""
        return {"model": self.module.state_dict(), "updates": self.updates, "decay": self.decay}

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state["model"])
        self.updates = int(state["updates"])
