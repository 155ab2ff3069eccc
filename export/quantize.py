"""int8 static quantization with ONNX Runtime: QDQ, per-channel 8-bit weights, uint8 activations.

Only Conv, MatMul and Gemm are quantized (with Relu/Clip folded into its conv, and Pad): they
carry nearly all the MACs, and everything else (sparsemax, LayerNorm, softmax, the Legendre propagation's
reshapes) stays float. The pose head's last Gemm stays float by default: its 12 outputs mix rotation
entries in [-1, 1] with translation codes on other scales under one activation scale.
Measured on the trained edge model (800 held-out crops, docs/RESULTS.md): everything quantized
0.0 points ADD(-S) and 4.7 mm mean ADD drift; head MLP quantized with the last Gemm float +0.1
points and 3.5 mm, at 0.27x the fp32 file; the whole head float -0.1 points and 3.3 mm but
0.38x the file. So the default keeps just that last layer float.
The self-attention distilling convs (`/stages.N/conv/Conv`, one in the edge model) stay float
too: OpenVINO's fused int8 kernel for that conv, whose input is the token sequence transposed
and reshaped back into a grid, gives outputs 0.72 (relative) away from ONNX Runtime's on the
same int8 file, and all of OpenVINO's extra drift came from it (mean |output - fp32| 0.067 vs ORT's
0.015 with it quantized; 0.015 for both with it float; found by comparing every dequantized
activation of the two runtimes). ONNX Runtime's own drift does not change.
Activations are uint8. Weights (`weights=`):
- "portable" (default): uint8 weights for the convolutions and matrix products ONNX Runtime runs
  as a GEMM, int8 for the depthwise convs. On x86-64 CPUs without VNNI (AVX2 only) ONNX Runtime's
  u8 x s8 GEMM adds pairs of products into int16 (vpmaddubsw), which saturates with full-range
  weights: the Dec 17 edge file lost 5.4 points and drifted 9.8 mm there. Its u8 x u8 GEMM
  widens to 16 bits first and cannot saturate; its depthwise kernel sums in int32 either way, and
  is 10-70x slower with uint8 weights, so those keep int8. On the stage 4 edge model, over 1,199
  validation crops on an AVX2 host: 3.3 mm and -0.3 points, at the time of all-int8 weights
  (benchmarks.quant_variants, docs/bench/int8_weights_dec18.md).
- "s8": int8 weights everywhere (u8s8), the files shipped before Dec 18. Exact on VNNI x86-64
  (its int32 dot product cannot saturate; the Dec 17 file drifted 3.2 mm there) and on ARM, and
  maybe faster than portable there (not measured: the AVX2 host had no VNNI to compare on); use
  it only for those targets, and run `parity` on the target CPU.
`reduce_range` (7-bit weights) is ORT's own answer to the saturation, but it cost the same model
6.2 mm (-1.2 points): one bit less on every weight is worse than the wider sum.
The convolutions' weights are then re-rounded with GPTQ on the calibration crops (`rounding=`,
export/gptq.py): the same grid, integers chosen for the layer's output instead of each weight's
nearest point. On the edge model it took the int8 file's drift from 3.1 to 2.1 mm.
Last, the Q/DQ pairs where int8 computes nothing are removed (`float_boundaries=`,
`boundaries_in_float`): the image input, and the Gemm/MatMul outputs that only float ops read
(GELU, sparsemax, residual adds). Those Gemm/MatMul still run in integer kernels, and the pairs
only rounded their results to 8 bits on the way into float ops; the stem conv that reads the
image runs in float. Edge model: 2.1 -> 1.6 mm on the test split.
Then, on that final graph, the convolutions' weights are fitted again, one layer after another,
to the int8 inputs the layers before them give them (`rounding="sequential"`, the default): each
layer's target is fp32's output, so it absorbs part of the rounding upstream, and its bias takes
the mean error left. Edge model: 1.6 -> 1.4 mm on the test split.
The activations' ranges (`method=`) are "mse" by default (export/mse_ranges.py): each tensor's
range clipped where its own quantize-dequantize error on every value of the calibration crops
is least, not the whole range those crops reach (MinMax); 41 of the edge model's 66 activation
steps shrank, to 0.61-0.92x. Edge model: 1.38 -> 1.17 mm on validation crops (docs/RESULTS.md).
"""

from __future__ import annotations

import logging
import re
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx

from export.float_ops import QUANTIZED_OPS, adds_in_float, boundaries_in_float
from export.gptq import round_conv_weights
from export.mse_ranges import mse_ranges, ranges_key
from runtime.errors import PoselectrError
from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT, ModelMetadata
from runtime.model_file import atomic_write_bytes, read_metadata, set_metadata, write_model

METHODS = ("minmax", "percentile", "entropy", "mse")
WEIGHT_SCHEMES = ("portable", "s8")
ROUNDINGS = ("sequential", "gptq", "nearest")
# What the quantizer is told to quantize: the MAC-carrying ops, and Relu, which it folds into the
# preceding conv's output scale instead of leaving a DQ -> Relu -> Q round trip after it
# (without it the int8 edge model took 1.15x the time at 21.8 vs 23.8 dB output SQNR, ADD(-S)
# within noise: benchmarks/quant_variants.py, docs/BENCHMARKS.md).
# Clip is EfficientNet-Lite's ReLU6, folded the same way; Pad is its static 'SAME' padding, kept
# in uint8 (zero pads to the zero point) rather than a float round trip on every stride-2 input.
OP_TYPES_TO_QUANTIZE = QUANTIZED_OPS + ("Relu", "Clip", "Pad")
# /head/geometry/: the crop-geometry input (`--crop-geometry`) is a correction of a few percent
# whose rays reach past the calibration boxes' on other cameras; 3 x hidden MACs, kept float
DEFAULT_FLOAT_SCOPES = ("/head/out/", "/head/geometry/")
DISTILL_CONV = re.compile(r"^/stages\.\d+/conv/Conv$")


@dataclass
class QuantizeResult:
    path: Path
    method: str
    excluded_nodes: list[str]
    quantized_nodes: int


class ArrayReader:
    """onnxruntime CalibrationDataReader over (N,3,S,S) images and (N,) object indices, and the
    crops' (N,3) geometry for a model that reads it."""

    def __init__(self, images: np.ndarray, obj_index: np.ndarray, batch_size: int = 1,
                 geometry: np.ndarray | None = None) -> None:
        self.images, self.obj_index, self.batch_size = images, obj_index, batch_size
        self.geometry = geometry
        self.pos = 0

    def get_next(self) -> dict | None:
        if self.pos >= len(self.images):
            return None
        sl = slice(self.pos, self.pos + self.batch_size)
        self.pos += self.batch_size
        feed = {INPUT_IMAGE: self.images[sl].astype(np.float32),
                INPUT_OBJECT: self.obj_index[sl].astype(np.int64)}
        if self.geometry is not None:
            feed[INPUT_GEOMETRY] = self.geometry[sl].astype(np.float32)
        return feed

    def rewind(self) -> None:
        self.pos = 0

    def __iter__(self):
        self.rewind()
        return iter(self.get_next, None)


def quantizable_nodes(model_path: str | Path) -> list[str]:
    """Names of the Conv/MatMul/Gemm nodes of an fp32 model, in graph order."""
    proto = onnx.load(str(model_path))
    return [n.name for n in proto.graph.node if n.op_type in QUANTIZED_OPS]


def is_depthwise(node: onnx.NodeProto) -> bool:
    """A grouped Conv (Lite0's depthwise convs): ORT runs it with its own int32 kernel, not a GEMM."""
    group = next((a.i for a in node.attribute if a.name == "group"), 1)
    return node.op_type == "Conv" and group > 1


def gemm_weight_overrides(model_path: str | Path) -> dict[str, list[dict]]:
    """`TensorQuantOverrides` giving uint8 per-channel weights to every Conv (not depthwise),
    Gemm and MatMul whose weight is an initializer: the "portable" scheme (module doc)."""
    from onnxruntime.quantization import QuantType

    proto = onnx.load(str(model_path))
    inits = {i.name for i in proto.graph.initializer}
    overrides: dict[str, list[dict]] = {}
    for n in proto.graph.node:
        if n.op_type not in QUANTIZED_OPS or len(n.input) < 2 or n.input[1] not in inits or is_depthwise(n):
            continue
        if n.op_type == "Conv":
            axis = 0  # (out, in, kh, kw)
        else:  # Gemm B is (in, out) unless transB; MatMul B is (in, out)
            axis = 0 if next((a.i for a in n.attribute if a.name == "transB"), 0) else 1
        overrides[n.input[1]] = [{"axis": axis, "quant_type": QuantType.QUInt8}]
    return overrides


def default_float_nodes(model_path: str | Path) -> list[str]:
    """Nodes kept float by default: the pose head's output layer, the distilling convs (see
    module doc) and the crop-geometry input's layer (`DEFAULT_FLOAT_SCOPES`)."""
    return [n for n in quantizable_nodes(model_path)
            if any(s in n for s in DEFAULT_FLOAT_SCOPES) or DISTILL_CONV.match(n)]


def _mse_ranges_cached(fp32_path: Path, pre: Path, images: np.ndarray, obj_index: np.ndarray,
                       geometry: np.ndarray | None, tmp: Path, op_types: list[str],
                       ranges_cache: Path | None) -> Path:
    """The calibration cache of `mse_ranges` for `pre`: `ranges_cache` where its key matches
    these inputs, else fitted in `tmp` (and copied to `ranges_cache`, key after ranges: a crash
    between the two leaves a key that no longer matches, so the next call fits again)."""
    key = None if ranges_cache is None else ranges_key(Path(fp32_path), [images, obj_index, geometry], op_types)
    key_file = None if ranges_cache is None else Path(f"{ranges_cache}.key")
    if key is not None and Path(ranges_cache).exists() and key_file.exists() and key_file.read_text() == key:
        return Path(ranges_cache)
    cache = tmp / "ranges.json"
    mse_ranges(pre, ArrayReader(images, obj_index, geometry=geometry), tmp, cache, op_types)
    if ranges_cache is not None:
        atomic_write_bytes(Path(ranges_cache), lambda f: f.write(cache.read_bytes()))
        atomic_write_bytes(key_file, lambda f: f.write(key.encode()))
    return cache


def quantize_int8(fp32_path: str | Path, out_path: str | Path, images: np.ndarray,
                  obj_index: np.ndarray, method: str = "mse",
                  exclude: Sequence[str] | None = None, percentile: float = 99.999, *,
                  per_channel: bool = True, activation_type: str = "QUInt8",
                  op_types: Sequence[str] | None = None,
                  extra_options: dict | None = None, reduce_range: bool = False,
                  weights: str = "portable", geometry: np.ndarray | None = None,
                  rounding: str = "sequential", float_adds: bool = True,
                  float_boundaries: bool = True, ranges_cache: Path | None = None,
                  progress: Callable[[int, int, str], None] | None = None) -> QuantizeResult:
    """Statically quantize an exported fp32 model; the metadata is carried over (precision int8).

    Args:
        fp32_path: model written by `export_onnx`.
        out_path: the int8 model, written atomically.
        images: (N, 3, S, S) float32 calibration crops, preprocessed as the runtime does.
        obj_index: (N,) int64 object indices of those crops.
        method: "mse" (default): each activation's range clipped to its least rounding error
            (export/mse_ranges.py; the edge model's validation drift 1.38 -> 1.17 mm); "minmax": the
            calibration crops' whole range, ONNX Runtime's own; "percentile" or "entropy".
        exclude: node names kept float; None means `default_float_nodes`.
        percentile: the kept percentile of `method="percentile"`.
        per_channel: 8-bit weights per output channel (default) or per tensor.
        activation_type: "QUInt8" (default: the fastest here) or "QInt8".
        op_types: op types to quantize; None means `OP_TYPES_TO_QUANTIZE`.
        extra_options: onnxruntime `quantize_static` extra options over the defaults
            (asymmetric activations, symmetric weights), e.g. per-tensor `TensorQuantOverrides`.
        reduce_range: 7-bit weights ([-64, 64]). x86-64 CPUs without VNNI (AVX2 only) multiply
            u8 x s8 pairs into int16 sums that saturate with full-range weights; 7 bits cannot
            saturate there, at the cost of one bit of weight precision.
        weights: "portable" (uint8 GEMM weights, int8 depthwise: exact on every CPU) or "s8"
            (int8 everywhere: for VNNI x86-64 and ARM only; saturates on AVX2-only x86-64).
        geometry: (N, 3) float32 crop geometry of the calibration crops; required by a model
            that reads it (`metadata.crop_geometry`).
        rounding: "sequential" (default): the convolutions' int8 weights fitted layer after
            layer to the int8 inputs the layers before them give them, fp32's outputs as the
            target, rounded with GPTQ, their biases corrected (export/gptq.py; the edge model's
            test drift 1.62 -> 1.40 mm; an int8 and an fp32 graph run per layer: minutes on
            the edge model);
            "gptq": each layer rounded against fp32's own inputs (3.1 -> 2.1 mm against nearest);
            "nearest": each weight to its nearest grid point, ONNX Runtime's own.
        float_adds: add quantized activations in float (`adds_in_float`), so those adds compute
            the same on every CPU; False leaves them to ONNX Runtime's QLinearAdd fusion.
        float_boundaries: no quantization where int8 computes nothing (`boundaries_in_float`):
            the image input, and the Gemm/MatMul outputs that only float ops read (the edge
            model's drift 2.1 -> 1.6 mm at the same speed); False keeps the quantizer's graph.
        ranges_cache: with `method="mse"`, a file for the activation ranges: read where it
            holds the ranges of this fp32 model, these calibration crops and `op_types` (a
            sha256 of them in `ranges_cache`.key), fitted and written atomically otherwise.
            They do not depend on `exclude`, so an export that re-quantizes one model with
            other float nodes (accuracy_aware) fits them once.
        progress: called with (layer, layers, name) as `rounding="sequential"` fits each layer.
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if method not in METHODS:
        raise PoselectrError(f"unknown calibration method {method!r}; use {', '.join(METHODS)}")
    if len(images) == 0:
        raise PoselectrError("the calibration set is empty; give --calib a folder or dataset "
                             "with images (a few hundred crops is typical)")
    meta = read_metadata(fp32_path)
    if images.shape[1:] != (3, meta.input_size, meta.input_size):
        raise PoselectrError(
            f"calibration crops are {tuple(images.shape[1:])} but the model takes "
            f"(3, {meta.input_size}, {meta.input_size}); rebuild the calibration set for it"
        )
    if meta.crop_geometry and (geometry is None or np.shape(geometry) != (len(images), 3)):
        raise PoselectrError(f"{fp32_path} reads each crop's geometry: calibrate it with the crops' "
                             f"(N, 3) geometry (from a BOP root: --calib ROOT), got "
                             f"{None if geometry is None else np.shape(geometry)}")
    geometry = geometry if meta.crop_geometry else None
    exclude = list(default_float_nodes(fp32_path) if exclude is None else exclude)
    calib = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
             "entropy": CalibrationMethod.Entropy, "mse": CalibrationMethod.MinMax}[method]
    extra = {"ActivationSymmetric": False, "WeightSymmetric": True}
    if method == "percentile":
        extra["CalibPercentile"] = percentile
    extra.update(extra_options or {})
    if method == "mse" and (extra.get("ActivationSymmetric") or extra.get("SmoothQuant")):
        # the search scores asymmetric uint8 grids; ORT would widen a symmetric one, and
        # SmoothQuant recomputes the ranges with MinMax over the cache
        raise PoselectrError("the mse calibration fits asymmetric activation ranges: drop "
                             "ActivationSymmetric / SmoothQuant, or use method='minmax'")
    if weights not in WEIGHT_SCHEMES:
        raise PoselectrError(f"unknown int8 weight scheme {weights!r}; use {' or '.join(WEIGHT_SCHEMES)}")
    if weights == "portable":
        # user overrides win, tensor by tensor
        extra["TensorQuantOverrides"] = {**gemm_weight_overrides(fp32_path),
                                         **extra.get("TensorQuantOverrides", {})}
    if rounding not in ROUNDINGS:
        raise PoselectrError(f"unknown int8 weight rounding {rounding!r}; use {', '.join(ROUNDINGS)}")
    if activation_type not in ("QUInt8", "QInt8"):
        raise PoselectrError(f"activation_type must be QUInt8 or QInt8, got {activation_type!r}")
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
        q = Path(tmp) / "q.onnx"
        cache = None
        if method == "entropy":
            cache = Path(tmp) / "ranges.json"
            _entropy_ranges(pre, Path(tmp), images, obj_index, cache, geometry=geometry)
        elif method == "mse":
            cache = _mse_ranges_cached(fp32_path, pre, images, obj_index, geometry, Path(tmp),
                                       list(op_types or OP_TYPES_TO_QUANTIZE), ranges_cache)
        with _ClippedBiasWarningsDropped(weights == "portable"):
            quantize_static(str(pre), str(q), ArrayReader(images, obj_index, geometry=geometry),
                            quant_format=QuantFormat.QDQ,
                            op_types_to_quantize=list(op_types or OP_TYPES_TO_QUANTIZE),
                            per_channel=per_channel, activation_type=getattr(QuantType, activation_type),
                            weight_type=QuantType.QInt8, nodes_to_exclude=exclude,
                            calibrate_method=calib, extra_options=extra, reduce_range=reduce_range,
                            calibration_cache_path=cache)
        proto, pre_proto = onnx.load(str(q)), onnx.load(str(pre))
        if weights == "portable":  # against the graph that was quantized: its names
            fit_uint8_weight_biases(proto, pre_proto)
        feeds = ArrayReader(images, obj_index, 16 if _dynamic_batch(pre_proto) else 1, geometry)
        if rounding == "gptq":  # after the scales are final
            round_conv_weights(proto, pre_proto, feeds)
        if float_adds:
            adds_in_float(proto)
        if float_boundaries:
            boundaries_in_float(proto)
        if rounding == "sequential":  # on the final graph: its int8 inputs are what is fitted to
            round_conv_weights(proto, pre_proto, feeds, sequential=True, progress=progress)
    set_metadata(proto, _with_precision(meta, "int8"))
    write_model(proto, out_path)
    quantized = sum(1 for n in proto.graph.node if n.op_type == "DequantizeLinear")
    return QuantizeResult(Path(out_path), method, exclude, quantized)


def _dynamic_batch(proto: onnx.ModelProto) -> bool:
    dim = proto.graph.input[0].type.tensor_type.shape.dim
    return bool(dim) and not dim[0].HasField("dim_value")


class _ClippedBiasWarningsDropped:
    """Drops ONNX Runtime's "bias exceeds the range of a int32" warnings while active: with
    uint8 weights `fit_uint8_weight_biases` refits exactly those biases afterwards."""

    def __init__(self, active: bool) -> None:
        self.active = active

    def filter(self, record) -> bool:
        return "exceeds the range of a int32" not in record.getMessage()

    def __enter__(self):
        if self.active:
            logging.getLogger().addFilter(self)
        return self

    def __exit__(self, *exc) -> None:
        logging.getLogger().removeFilter(self)


def fit_uint8_weight_biases(proto: onnx.ModelProto, fp32: onnx.ModelProto) -> int:
    """Widen the weight scale of uint8-weight channels whose int32 bias would clip; in place.

    A channel with near-zero weights gets a tiny weight scale, and bias scale = input scale x
    weight scale, so its bias can overflow int32 and clip (the stage 4 edge model had a bias of
    -5.9 read back as -0.76). ONNX Runtime widens such weight scales for int8 weights but skips
    uint8 ones; this does the same for them: the smallest weight scale whose bias fits, with the
    channel's weights requantized to it. Returns the number of channels changed.
    """
    from onnx import numpy_helper

    float_inits = {t.name: t for t in fp32.graph.initializer}
    inits = {t.name: t for t in proto.graph.initializer}
    dq_of = {n.output[0]: n for n in proto.graph.node if n.op_type == "DequantizeLinear"}
    limit = float(np.iinfo(np.int32).max)
    changed = 0
    for node in proto.graph.node:
        if node.op_type not in ("Conv", "Gemm") or len(node.input) < 3:
            continue
        wdq, bdq = dq_of.get(node.input[1]), dq_of.get(node.input[2])
        if wdq is None or bdq is None or inits.get(wdq.input[0]) is None or inits.get(bdq.input[0]) is None:
            continue
        wq_t = inits[wdq.input[0]]
        if wq_t.data_type != onnx.TensorProto.UINT8 or len(wdq.input) < 3:
            continue
        w_name, b_name = wq_t.name.removesuffix("_quantized"), bdq.input[0].removesuffix("_quantized")
        if w_name not in float_inits or b_name not in float_inits:
            continue
        bias = numpy_helper.to_array(float_inits[b_name]).astype(np.float64)
        b_scale = numpy_helper.to_array(inits[bdq.input[1]]).astype(np.float64)
        w_scale = numpy_helper.to_array(inits[wdq.input[1]]).astype(np.float64)
        if w_scale.shape != bias.shape:  # per-tensor weights: one scale for every channel
            continue
        in_scale = b_scale / np.where(w_scale > 0, w_scale, 1.0)
        need = np.abs(bias) * 1.0001 / (limit * np.where(in_scale > 0, in_scale, 1.0))
        bad = (need > w_scale) & (in_scale > 0)
        if not bad.any():
            continue
        axis = next((a.i for a in wdq.attribute if a.name == "axis"), 1)
        w = np.moveaxis(numpy_helper.to_array(float_inits[w_name]).astype(np.float64), axis, 0)
        wq = np.moveaxis(numpy_helper.to_array(wq_t), axis, 0).copy()
        zp = numpy_helper.to_array(inits[wdq.input[2]]).astype(np.int64)
        w_scale[bad] = need[bad]
        for c in np.flatnonzero(bad):
            wq[c] = np.clip(np.round(w[c] / w_scale[c]) + zp[c], 0, 255)
        b_scale = in_scale * w_scale
        bq = np.round(bias / b_scale).astype(np.int32)
        for name, arr, dtype in ((wq_t.name, np.moveaxis(wq, 0, axis), np.uint8),
                                 (wdq.input[1], w_scale, np.float32), (bdq.input[1], b_scale, np.float32),
                                 (bdq.input[0], bq, np.int32)):
            inits[name].CopyFrom(numpy_helper.from_array(np.ascontiguousarray(arr, dtype=dtype), name))
        changed += int(bad.sum())
    return changed


def _entropy_ranges(model: Path, tmp: Path, images: np.ndarray, obj_index: np.ndarray,
                    cache: Path, num_bins: int = 2048, num_quantized_bins: int = 128,
                    geometry: np.ndarray | None = None) -> None:
    """Entropy (KL) ranges with a real histogram, written as ORT's calibration cache.

    quantize_static does not pass the histogram sizes through, and its Entropy default (128
    bins into 128 quantized bins) leaves KL nothing to choose: the ranges equal MinMax's. 2048
    bins into 128 is TensorRT's setting.
    """
    from onnxruntime.quantization.calibrate import CalibrationMethod, create_calibrator, save_tensors_data

    calibrator = create_calibrator(
        model, list(OP_TYPES_TO_QUANTIZE), augmented_model_path=str(tmp / "augmented.onnx"),
        calibrate_method=CalibrationMethod.Entropy,
        extra_options={"symmetric": False, "num_bins": num_bins,
                       "num_quantized_bins": num_quantized_bins})
    calibrator.collect_data(ArrayReader(images, obj_index, geometry=geometry))
    save_tensors_data(calibrator.compute_data(), cache)


def _with_precision(meta: ModelMetadata, precision: str) -> ModelMetadata:
    from dataclasses import replace

    return replace(meta, precision=precision)
