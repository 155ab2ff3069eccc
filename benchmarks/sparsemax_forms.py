"""Sparsemax written four ways, exported to ONNX and timed in ONNX Runtime on attention shapes.

    python -m benchmarks.sparsemax_forms [--threads 1,2] [--runs 300]

The int8 profile of the edge model (benchmarks/profile_int8.py) puts sparsemax's TopK (sort
with k = the row length) at ~15% of the whole model's time, most of it in the first attention
block (4 heads x 64 x 64 scores). This compares, on the same scores:

* ``topk``: poselectr.layers.sparsemax (TopK + CumSum + ReduceMax), the exported form today;
* ``pairwise``: sort-free and exact: element i is in the support iff 1 + k_i z_i > s_i, with
  k_i = #{j: z_j >= z_i} and s_i = sum of those z_j (an n x n comparison per row);
* ``michelot-T``: Michelot's fixed point, T unrolled steps: tau <- (sum_{z > tau} z - 1) /
  #{z > tau}, from tau = max - 1 (a lower bound); exact once the support stops changing (tau
  only rises, the support only shrinks): the error column checks that, and a table of the
  steps random score rows need says how many to unroll;
* ``softmax``: the `softmax` ablation variant, for scale.

Each form's max |difference| from ``topk`` on random scores is printed next to its time;
timings are interleaved in one process (one session per form, same thread count), as ratios to
``topk``.
"""

from __future__ import annotations

import argparse
import io
import sys
import time

import numpy as np
import torch

from poselectr.layers.sparsemax import sparsemax


def pairwise(z: torch.Tensor) -> torch.Tensor:
    zi, zj = z.unsqueeze(-1), z.unsqueeze(-2)
    ge = (zj >= zi).to(z.dtype)  # (..., n, n): [z_j >= z_i]
    k = ge.sum(-1)
    s = (ge * zj).sum(-1)
    support = (1 + k * z > s).to(z.dtype)
    tau = ((support * z).sum(-1, keepdim=True) - 1) / support.sum(-1, keepdim=True)
    return torch.relu(z - tau)


def michelot(steps: int):
    def f(z: torch.Tensor) -> torch.Tensor:
        # max - 1 is a lower bound of tau (the top element alone already leaves <= 1 of mass)
        tau = z.amax(-1, keepdim=True) - 1
        for _ in range(steps):
            support = (z > tau).to(z.dtype)
            tau = ((support * z).sum(-1, keepdim=True) - 1) / support.sum(-1, keepdim=True)
        return torch.relu(z - tau)

    return f


FORMS = {"topk": lambda z: sparsemax(z, -1), "pairwise": pairwise, "michelot-3": michelot(3),
         "michelot-5": michelot(5), "michelot-8": michelot(8), "softmax": lambda z: torch.softmax(z, -1)}


class Wrap(torch.nn.Module):
    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, z):
        return self.fn(z)


def export(fn, shape) -> bytes:
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Wrap(fn), (torch.randn(*shape),), buf, input_names=["z"],
                          output_names=["p"], opset_version=17, dynamo=False)
    return buf.getvalue()


def michelot_steps(n: int, scale: float, rows: int = 4096, seed: int = 0) -> int:
    """Most Michelot steps any of `rows` random N(0, scale^2) score rows needed to converge."""
    z = np.random.default_rng(seed).standard_normal((rows, n)) * scale
    tau = z.max(-1, keepdims=True) - 1
    last = np.zeros(rows, int)
    for t in range(1, n + 2):
        support = z > tau
        new = ((support * z).sum(-1, keepdims=True) - 1) / support.sum(-1, keepdims=True)
        changed = (new != tau)[:, 0]
        last[changed] = t
        tau = new
        if not changed.any():
            break
    return int(last.max())


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort

    from runtime.session import PoseSession

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", default="1,2")
    p.add_argument("--runs", type=int, default=300)
    p.add_argument("--shapes", default="1x4x64x64,1x4x16x16,1x8x256x256",
                   help="score shapes (B x heads x N x N): edge stage 0 and 1, paper stage 0")
    a = p.parse_args(argv)
    scales = (0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 20.0)
    print("### Michelot steps to converge (worst of 4096 random rows, scores N(0, s^2))\n")
    print("| N | " + " | ".join(f"s={s:g}" for s in scales) + " |")
    print("|---:|" + "---:|" * len(scales))
    for n in (16, 64, 256, 1024):
        print(f"| {n} | " + " | ".join(str(michelot_steps(n, s)) for s in scales) + " |")
    rng = np.random.default_rng(0)
    for shape_text in a.shapes.split(","):
        shape = tuple(int(v) for v in shape_text.split("x"))
        # attention logits: scaled dot products of unit-variance features are O(1), a few large
        z = (rng.standard_normal(shape) * 2.0).astype(np.float32)
        ref = sparsemax(torch.from_numpy(z).double(), -1).numpy()
        models = {name: export(fn, shape) for name, fn in FORMS.items()}
        for threads in (int(t) for t in a.threads.split(",")):
            sessions = {n: ort.InferenceSession(m, PoseSession._options(threads, "all", False),
                                                providers=["CPUExecutionProvider"])
                        for n, m in models.items()}
            errors = {n: float(np.abs(s.run(None, {"z": z})[0] - ref).max()) for n, s in sessions.items()}
            times = {n: [] for n in sessions}
            for _ in range(10):
                for s in sessions.values():
                    s.run(None, {"z": z})
            for _ in range(a.runs):  # interleaved: one call of each form per turn
                for n, s in sessions.items():
                    t0 = time.perf_counter()
                    s.run(None, {"z": z})
                    times[n].append((time.perf_counter() - t0) * 1e3)
            base = np.median(times["topk"])
            print(f"\n### scores {shape_text}, {threads} thread(s), {a.runs} interleaved runs\n")
            print("| form | p50 ms | x topk | max abs diff vs exact | ONNX ops |")
            print("|---|---:|---:|---:|---|")
            for n in sessions:
                import onnx

                ops = sorted({x.op_type for x in onnx.load_from_string(models[n]).graph.node})
                med = float(np.median(times[n]))
                note = " (not sparsemax)" if n == "softmax" else ""
                print(f"| {n} | {med:.3f} | {med / base:.2f} | {errors[n]:.1e}{note} | {' '.join(ops)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
