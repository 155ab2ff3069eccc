"""GPTQ weight rounding for the convolutions of a QDQ int8 model.

Rounding each int8 weight to its nearest grid point is optimal weight by weight, not for the
layer's output: the rounding errors of the weights that read correlated inputs (neighbouring
pixels, the same pixel's channels) add up. GPTQ (Frantar et al., 2023, after Optimal Brain
Quantization) rounds the weights of a layer one input at a time and moves the weights not yet
rounded to compensate, minimising the layer's output error over its calibration inputs X,
||W X - W_q X||^2, with the Hessian H = X X^T.

Measured on the trained edge model (160 px, the int8 file of Dec 20, validation crops of
data/synth_val; docs/RESULTS.md), as mean ADD drift from fp32: the weights' nearest rounding alone
(activations float) 2.4 mm; in separate runs, the stem's weights alone (27 per channel) 1.8 mm and
the depthwise convs' alone (9 or 25) 2.8 mm. The whole int8 file drifts 3.1 mm, and 2.1 mm with
GPTQ on its convolutions; the activations' own quantization (2.0 mm alone) is most of what is left.

Only the grid's integers change: the scales and zero points the quantizer chose stay, and no
integer leaves the range the quantizer used for that tensor, so the file runs on the same kernels
(the portable scheme's uint8 weights cannot saturate, 7-bit weights stay 7-bit).
The Hessians come from the fp32 graph's conv inputs on the calibration crops, so every layer is
fitted to what fp32 feeds it, not to the upstream layers' int8 errors.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import onnx
from numpy.lib.stride_tricks import sliding_window_view
from onnx import numpy_helper

DAMPING = 0.01  # of the mean diagonal, GPTQ's default: keeps H invertible on flat inputs
# patch positions per layer and calibration batch that enter H: a K x K Hessian needs far fewer
# than the 100k a 16-crop batch of the 160-px stem has, and X X^T costs K^2 per position
# (ResNet-50's 3x3x512 convs: K = 4,608)
POSITIONS_PER_BATCH = 4096


def gptq_round(weights: np.ndarray, hessian: np.ndarray, scale: np.ndarray, zero_point: np.ndarray,
               qmin: np.ndarray | float, qmax: np.ndarray | float,
               damping: float = DAMPING) -> np.ndarray:
    """Integers for `weights` on the grid (q - zero_point) * scale, minimising the output error.

    Args:
        weights: (O, K) float weights, one row per output channel.
        hessian: (K, K) input second moments E[x x^T] shared by all rows, or (O, K, K), one per
            row (a depthwise conv: each channel reads its own input).
        scale: (O,) grid step per row.
        zero_point: (O,) grid zero per row.
        qmin, qmax: the integer range, () or (O,).
        damping: added to H's diagonal, times its mean.

    Returns:
        (O, K) int64 grid integers in [qmin, qmax]. With a diagonal H (uncorrelated inputs) they
        are the nearest rounding.
    """
    w = np.array(weights, dtype=np.float64)
    out, k = w.shape
    h = np.array(hessian, dtype=np.float64)
    h = np.broadcast_to(h, (out, k, k)).copy() if h.ndim == 3 else h[None].copy()
    diag = np.diagonal(h, axis1=1, axis2=2)
    dead = diag <= 0  # inputs that are always 0: any rounding of their weights is exact
    add = damping * diag.mean(axis=1, keepdims=True) + dead
    idx = np.arange(k)
    h[:, idx, idx] += np.where(add > 0, add, 1.0)
    u = np.swapaxes(np.linalg.cholesky(np.linalg.inv(h)), 1, 2)  # upper: H^-1 = U^T U
    s = np.asarray(scale, np.float64).reshape(out)
    zp = np.asarray(zero_point, np.float64).reshape(out)
    qmin = np.broadcast_to(np.asarray(qmin, np.float64), (out,))
    qmax = np.broadcast_to(np.asarray(qmax, np.float64), (out,))
    q = np.empty((out, k), np.int64)
    shared = u.shape[0] == 1
    for j in range(k):
        qj = np.clip(np.round(w[:, j] / s) + zp, qmin, qmax)
        q[:, j] = qj
        row = u[0, j] if shared else u[:, j]
        err = (w[:, j] - (qj - zp) * s) / (row[j] if shared else row[:, j])
        w[:, j + 1:] -= err[:, None] * (row[None, j + 1:] if shared else row[:, j + 1:])
    return q


def conv_patches(x: np.ndarray, node: onnx.NodeProto, kernel: tuple[int, int]) -> np.ndarray:
    """The input patches a 2-D Conv node multiplies its weights with.

    Args:
        x: (N, C, H, W) the conv's input.
        node: the Conv (its pads, strides, dilations).
        kernel: (kh, kw).

    Returns:
        (C, kh * kw, N * Ho * Wo) float32, in the order of the weights' (C, kh, kw) flattening.
    """
    attrs = {a.name: list(a.ints) for a in node.attribute if a.ints}
    pads = attrs.get("pads", [0, 0, 0, 0])
    sh, sw = attrs.get("strides", [1, 1])
    dh, dw = attrs.get("dilations", [1, 1])
    kh, kw = kernel
    x = np.pad(x.astype(np.float32), ((0, 0), (0, 0), (pads[0], pads[2]), (pads[1], pads[3])))
    win = sliding_window_view(x, ((kh - 1) * dh + 1, (kw - 1) * dw + 1), axis=(2, 3))
    win = win[:, :, ::sh, ::sw, ::dh, ::dw]  # (N, C, Ho, Wo, kh, kw)
    n, c = win.shape[:2]
    return np.ascontiguousarray(win.transpose(1, 4, 5, 0, 2, 3)).reshape(c, kh * kw, -1)


@dataclass
class _Layer:
    node: onnx.NodeProto  # the Conv in the fp32 graph
    weight: np.ndarray  # (O, C/g, kh, kw)
    depthwise: bool
    hessian: np.ndarray | None = None
    count: int = 0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def add(self, x: np.ndarray) -> None:
        cols = conv_patches(x, self.node, self.weight.shape[2:])  # (C, kk, M)
        if cols.shape[-1] > POSITIONS_PER_BATCH:
            cols = cols[:, :, np.sort(self.rng.choice(cols.shape[-1], POSITIONS_PER_BATCH, replace=False))]
        if self.depthwise:
            h = np.matmul(cols, cols.transpose(0, 2, 1)).astype(np.float64)  # (C, kk, kk)
        else:
            flat = cols.reshape(-1, cols.shape[-1])
            h = (flat @ flat.T).astype(np.float64)  # (K, K)
        self.hessian = h if self.hessian is None else self.hessian + h
        self.count += cols.shape[-1]


def _layers(fp32: onnx.ModelProto, weights: set[str]) -> list[_Layer]:
    """The fp32 graph's 2-D Convs whose weight initializer is in `weights`, each used once."""
    inits = {t.name: t for t in fp32.graph.initializer}
    uses: dict[str, int] = {}
    for n in fp32.graph.node:
        for name in n.input:
            uses[name] = uses.get(name, 0) + 1
    layers = []
    for n in fp32.graph.node:
        if n.op_type != "Conv" or len(n.input) < 2 or n.input[1] not in weights or n.input[1] not in inits:
            continue
        attrs = {a.name: a for a in n.attribute}
        auto_pad = attrs["auto_pad"].s if "auto_pad" in attrs else b"NOTSET"
        if uses[n.input[1]] > 1 or auto_pad not in (b"", b"NOTSET"):
            continue  # a shared weight, or padding this module does not model: nearest rounding stays
        w = numpy_helper.to_array(inits[n.input[1]])
        group = attrs["group"].i if "group" in attrs else 1
        if w.ndim != 4 or group not in (1, w.shape[0]) or (group > 1 and w.shape[1] != 1):
            continue  # 1-D or partly grouped convs: none in these models; nearest rounding stays
        layers.append(_Layer(n, w.astype(np.float64), depthwise=group > 1))
    return layers


def collect_hessians(fp32: onnx.ModelProto, layers: list[_Layer], feeds: Iterable[dict]) -> None:
    """Accumulate each layer's E[x x^T] over the calibration feeds, running the fp32 graph."""
    import onnxruntime as ort

    probe = copy.deepcopy(fp32)
    outputs = {o.name for o in probe.graph.output}
    inputs = list(dict.fromkeys(layer.node.input[0] for layer in layers))
    probe.graph.output.extend(onnx.ValueInfoProto(name=t) for t in inputs if t not in outputs)
    so = ort.SessionOptions()
    so.log_severity_level = 3
    sess = ort.InferenceSession(probe.SerializeToString(), so, providers=["CPUExecutionProvider"])
    for feed in feeds:
        values = dict(zip(inputs, sess.run(inputs, feed)))
        for layer in layers:
            layer.add(values[layer.node.input[0]])


def round_conv_weights(proto: onnx.ModelProto, fp32: onnx.ModelProto, feeds: Iterable[dict],
                       damping: float = DAMPING) -> int:
    """Re-round, in place, the int8 weights of every quantized Conv of `proto` with GPTQ.

    Args:
        proto: the QDQ int8 model (ONNX Runtime's quantizer output: DequantizeLinear(W_q) -> Conv).
        fp32: the graph it was quantized from (same initializer names): its float weights and
            the convs' inputs.
        feeds: calibration feeds (dicts of input arrays) for the fp32 graph.

    Returns:
        The number of layers re-rounded (2-D convs with their own weight; others keep nearest
        rounding).
    """
    inits = {t.name: t for t in proto.graph.initializer}
    dq_of = {n.output[0]: n for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    # the quantizer names a weight W's integers W_quantized: that links the two graphs' convs
    weight_dq = {}
    for n in proto.graph.node:
        dq = dq_of.get(n.input[1]) if n.op_type == "Conv" and len(n.input) > 1 else None
        if (dq is not None and dq.input[0] in inits and dq.input[0].endswith("_quantized")
                and dq.input[1] in inits and (len(dq.input) < 3 or not dq.input[2] or dq.input[2] in inits)):
            weight_dq[dq.input[0].removesuffix("_quantized")] = dq
    layers = _layers(fp32, set(weight_dq))
    if not layers:
        return 0
    collect_hessians(fp32, layers, feeds)
    rounded = 0
    for layer in layers:
        dq = weight_dq[layer.node.input[1]]
        q_t = inits[dq.input[0]]
        q_old = numpy_helper.to_array(q_t)
        if q_old.shape != layer.weight.shape:
            continue
        out = q_old.shape[0]
        scale = np.broadcast_to(numpy_helper.to_array(inits[dq.input[1]]).astype(np.float64).reshape(-1), (out,))
        zp = (numpy_helper.to_array(inits[dq.input[2]]).astype(np.float64).reshape(-1)
              if len(dq.input) > 2 and dq.input[2] else np.zeros(1))
        zp = np.broadcast_to(zp, (out,))
        # the quantizer's own range for this tensor (symmetric, 8 or 7 bits), not the dtype's
        reach = float(np.abs(q_old.reshape(out, -1).astype(np.float64) - zp[:, None]).max())
        info = np.iinfo(q_old.dtype)
        lo, hi = np.maximum(zp - reach, info.min), np.minimum(zp + reach, info.max)
        hessian = layer.hessian / max(layer.count, 1)
        q = gptq_round(layer.weight.reshape(out, -1), hessian, scale, zp, lo, hi, damping)
        q_t.CopyFrom(numpy_helper.from_array(q.reshape(q_old.shape).astype(q_old.dtype), q_t.name))
        rounded += 1
    return rounded
