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

`sequential=True` (`--int8-rounding sequential`) fits each layer to those errors instead, one
layer after another in graph order: its inputs X_q are read from the int8 graph as re-rounded so
far, its target is the fp32 output W X, and the least-squares weights W* = W C H^-1 (C = X X_q^T,
H = X_q X_q^T) are what GPTQ then rounds; last, the layer's int32 bias takes the mean of what is
still off, E[W X - W_q X_q] per channel. Upstream layers' activation rounding is then partly
compensated downstream. Fitted all at once (every layer against the same int8 inputs), the layers
over-correct together: the edge model drifted 2.8-10.6 mm instead of 1.5. One after another,
1.50 -> 1.31 mm (validation crops; docs/RESULTS.md). A conv without a bias input (the quantizer
gives it no int32 bias to move; the edge model's `fine_proj`) keeps its mean error. Each layer
costs one run of the int8 graph and one of the fp32 graph over the calibration crops.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterable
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
    hessian: np.ndarray | None = None  # E[x_q x_q^T]: (K, K), or (C, kk, kk) depthwise
    cross: np.ndarray | None = None  # E[x x_q^T], the fp32 input against the int8 one (sequential)
    mean_fp32: np.ndarray | float = 0.0  # E[x]: (C, kk)
    mean_int8: np.ndarray | float = 0.0  # E[x_q]
    count: int = 0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def add(self, x: np.ndarray, x_int8: np.ndarray | None = None) -> None:
        """Accumulate one batch of the conv's (N, C, H, W) inputs: fp32's `x`, and for a sequential
        fit what the int8 graph feeds it, `x_int8` (same shape)."""
        kernel = self.weight.shape[2:]
        # an int8 input equal to fp32's (a float boundary): the same array, so C is H to the bit
        # (BLAS rounds X X^T and X Y^T differently) and the target is W itself
        same = x_int8 is None or np.array_equal(x, x_int8)
        cols = conv_patches(x, self.node, kernel)  # (C, kk, M)
        cols_q = cols if same else conv_patches(x_int8, self.node, kernel)
        if cols.shape[-1] > POSITIONS_PER_BATCH:
            pick = np.sort(self.rng.choice(cols.shape[-1], POSITIONS_PER_BATCH, replace=False))
            cols = cols[:, :, pick]
            cols_q = cols if same else cols_q[:, :, pick]
        h = self._moment(cols_q, cols_q)
        c = None if x_int8 is None else (h if same else self._moment(cols, cols_q))
        self.hessian = h if self.hessian is None else self.hessian + h
        if c is not None:
            self.cross = c if self.cross is None else self.cross + c
            self.mean_fp32 = self.mean_fp32 + cols.sum(-1, dtype=np.float64)
            self.mean_int8 = self.mean_int8 + cols_q.sum(-1, dtype=np.float64)
        self.count += cols.shape[-1]

    def _moment(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """sum a b^T over positions: per channel (C, kk, kk) for a depthwise conv, else (K, K)."""
        if self.depthwise:
            return np.matmul(a, b.transpose(0, 2, 1)).astype(np.float64)
        a, b = a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])
        return (a @ b.T).astype(np.float64)

    def target(self, damping: float) -> np.ndarray:
        """(O, K) the weights that map the int8 inputs closest to the fp32 outputs: W + W (C - H)
        (H + damping)^-1, which is W C H^-1 undamped. The damping acts on the correction only, so
        a layer whose int8 input equals its fp32 one keeps W exactly."""
        out = self.weight.shape[0]
        w = self.weight.reshape(out, -1)
        h, c = self.hessian / self.count, self.cross / self.count
        if self.depthwise:
            eye = np.eye(h.shape[1])
            damp = damping * np.diagonal(h, axis1=1, axis2=2).mean(axis=1)[:, None, None]
            live = np.trace(h, axis1=1, axis2=2) > 1e-12  # channels always 0 keep W
            fix = np.zeros_like(w)
            fix[live] = np.linalg.solve(np.swapaxes(h[live] + damp[live] * eye, 1, 2),
                                        np.einsum("ok,okm->om", w[live], c[live] - h[live])[..., None])[..., 0]
            return w + fix
        damped = h + damping * np.mean(np.diag(h)) * np.eye(h.shape[0])
        return w + np.linalg.solve(damped.T, (w @ (c - h)).T).T

    def bias_shift(self, rounded: np.ndarray) -> np.ndarray:
        """(O,) E[W x - W_q x_q] per output channel, with `rounded` (O, K) the dequantized W_q."""
        out = self.weight.shape[0]
        w = self.weight.reshape(out, -1)
        mf, mq = self.mean_fp32 / self.count, self.mean_int8 / self.count  # (C, kk)
        if self.depthwise:
            return np.einsum("ok,ok->o", w, mf) - np.einsum("ok,ok->o", rounded, mq)
        return w @ mf.reshape(-1) - rounded @ mq.reshape(-1)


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


def probe_session(proto: onnx.ModelProto, tensors: list[str]):
    """An ONNX Runtime session of `proto` that also returns the named intermediate tensors."""
    import onnxruntime as ort

    probe = copy.deepcopy(proto)
    outputs = {o.name for o in probe.graph.output}
    probe.graph.output.extend(onnx.ValueInfoProto(name=t) for t in dict.fromkeys(tensors) if t not in outputs)
    so = ort.SessionOptions()
    so.log_severity_level = 3
    return ort.InferenceSession(probe.SerializeToString(), so, providers=["CPUExecutionProvider"])


def collect_hessians(fp32: onnx.ModelProto, layers: list[_Layer], feeds: Iterable[dict]) -> None:
    """Accumulate each layer's E[x x^T] over the calibration feeds, running the fp32 graph."""
    inputs = list(dict.fromkeys(layer.node.input[0] for layer in layers))
    sess = probe_session(fp32, inputs)
    for feed in feeds:
        values = dict(zip(inputs, sess.run(inputs, feed)))
        for layer in layers:
            layer.add(values[layer.node.input[0]])


def _quantized_weights(proto: onnx.ModelProto) -> dict[str, tuple[onnx.NodeProto, onnx.NodeProto]]:
    """{float weight name: (its DequantizeLinear, the Conv reading it)} for the int8 graph's convs.

    The quantizer names a weight W's integers W_quantized: that links the two graphs' convs."""
    inits = {t.name for t in proto.graph.initializer}
    dq_of = {n.output[0]: n for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    found = {}
    for n in proto.graph.node:
        dq = dq_of.get(n.input[1]) if n.op_type == "Conv" and len(n.input) > 1 else None
        if (dq is not None and dq.input[0] in inits and dq.input[0].endswith("_quantized")
                and dq.input[1] in inits and (len(dq.input) < 3 or not dq.input[2] or dq.input[2] in inits)):
            found[dq.input[0].removesuffix("_quantized")] = (dq, n)
    return found


def _round_layer(layer: _Layer, weights: np.ndarray, dq: onnx.NodeProto, inits: dict,
                 damping: float) -> np.ndarray | None:
    """GPTQ-round (O, K) `weights` onto the grid of the int8 weight `dq` dequantizes, in place;
    returns the (O, K) dequantized result, or None where the shapes do not match."""
    q_t = inits[dq.input[0]]
    q_old = numpy_helper.to_array(q_t)
    if q_old.shape != layer.weight.shape:
        return None
    out = q_old.shape[0]
    scale = np.broadcast_to(numpy_helper.to_array(inits[dq.input[1]]).astype(np.float64).reshape(-1), (out,))
    zp = (numpy_helper.to_array(inits[dq.input[2]]).astype(np.float64).reshape(-1)
          if len(dq.input) > 2 and dq.input[2] else np.zeros(1))
    zp = np.broadcast_to(zp, (out,))
    # the quantizer's own range for this tensor (symmetric, 8 or 7 bits), not the dtype's
    reach = float(np.abs(q_old.reshape(out, -1).astype(np.float64) - zp[:, None]).max())
    info = np.iinfo(q_old.dtype)
    lo, hi = np.maximum(zp - reach, info.min), np.minimum(zp + reach, info.max)
    q = gptq_round(weights, layer.hessian / max(layer.count, 1), scale, zp, lo, hi, damping)
    q_t.CopyFrom(numpy_helper.from_array(q.reshape(q_old.shape).astype(q_old.dtype), q_t.name))
    return (q - zp[:, None]) * scale[:, None]


def _shift_bias(conv: onnx.NodeProto, shift: np.ndarray, inits: dict, dq_of: dict) -> bool:
    """Add (O,) `shift` to the int32 bias of an int8 conv, in place; False if it has none."""
    bdq = dq_of.get(conv.input[2]) if len(conv.input) > 2 and conv.input[2] else None
    if bdq is None or bdq.input[0] not in inits or bdq.input[1] not in inits:
        return False
    b_t = inits[bdq.input[0]]
    b = numpy_helper.to_array(b_t)
    if b.dtype != np.int32 or b.shape != shift.shape:
        return False
    step = numpy_helper.to_array(inits[bdq.input[1]]).astype(np.float64).reshape(-1)
    limit = np.iinfo(np.int32)
    moved = np.clip(b.astype(np.int64) + np.round(shift / np.where(step > 0, step, np.inf)), limit.min, limit.max)
    b_t.CopyFrom(numpy_helper.from_array(moved.astype(np.int32), b_t.name))
    return True


def round_conv_weights(proto: onnx.ModelProto, fp32: onnx.ModelProto, feeds: Iterable[dict],
                       damping: float = DAMPING, *, sequential: bool = False,
                       progress: Callable[[int, int, str], None] | None = None) -> int:
    """Re-round, in place, the int8 weights of every quantized Conv of `proto` with GPTQ.

    Args:
        proto: the QDQ int8 model (ONNX Runtime's quantizer output: DequantizeLinear(W_q) -> Conv).
            With `sequential`, the final graph: its int8 inputs are what each layer is fitted to.
        fp32: the graph it was quantized from (same initializer names): its float weights and
            the convs' inputs.
        feeds: calibration feeds (dicts of input arrays) for both graphs; iterated once, or once
            per layer with `sequential`.
        sequential: fit each layer, in graph order, to the fp32 output from the int8 inputs the
            layers re-rounded before it give it, and correct its bias (module docstring).
        progress: called with (layer number from 1, layers, conv name) as each layer starts.

    Returns:
        The number of layers re-rounded (2-D convs with their own weight; others keep nearest
        rounding).
    """
    inits = {t.name: t for t in proto.graph.initializer}
    quantized = _quantized_weights(proto)
    layers = _layers(fp32, set(quantized))
    if not layers:
        return 0
    if not sequential:
        collect_hessians(fp32, layers, feeds)
    dq_of = {n.output[0]: n for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    fp32_sess = probe_session(fp32, [layer.node.input[0] for layer in layers]) if sequential else None
    rounded = 0
    for i, layer in enumerate(layers):
        dq, conv = quantized[layer.node.input[1]]
        if progress is not None:
            progress(i + 1, len(layers), layer.node.name)
        weights = layer.weight.reshape(layer.weight.shape[0], -1)
        if sequential:
            int8_sess = probe_session(proto, [conv.input[0]])  # the int8 graph as re-rounded so far
            for feed in feeds:
                layer.add(fp32_sess.run([layer.node.input[0]], feed)[0],
                          int8_sess.run([conv.input[0]], feed)[0])
            weights = layer.target(damping)
        deq = _round_layer(layer, weights, dq, inits, damping)
        if deq is None:
            continue
        if sequential:
            _shift_bias(conv, layer.bias_shift(deq), inits, dq_of)
        rounded += 1
    return rounded
