"""Accuracy-aware int8: fall layers back to float until the ADD(-S) drop is within budget.

Like OpenVINO NNCF's quantize_with_accuracy_control, but driven by the pose metric itself:
1. quantize everything that may be quantized; measure ADD(-S) 0.1d on a validation split;
2. if the drop against fp32 exceeds the budget, rank the quantized nodes by their local
   quantization error (SQNR of each tensor before vs after its QDQ pair, from ORT's
   qdq_loss_debug on calibration data: lowest SQNR = most damaged);
3. return the worst nodes to float a few at a time, re-quantize and re-measure, until the drop
   is within budget or nothing is left to fall back.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from export.quantize import QUANTIZED_OPS, ArrayReader, QuantizeResult, default_float_nodes, quantize_int8

Evaluator = Callable[[Path], float]  # model path -> ADD(-S) 0.1d accuracy [%]


@dataclass
class AccuracyAwareResult:
    result: QuantizeResult
    fp32_accuracy: float
    int8_accuracy: float
    fell_back: list[str]
    trials: list[dict] = field(default_factory=list)

    @property
    def drop(self) -> float:
        return self.fp32_accuracy - self.int8_accuracy


def rank_by_quantization_error(fp32_path: Path, int8_path: Path, images: np.ndarray,
                               obj_index: np.ndarray, samples: int = 16,
                               geometry: np.ndarray | None = None) -> list[tuple[str, float]]:
    """(node name, SQNR dB) for quantized nodes, worst (lowest SQNR) first."""
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations,
        compute_activation_error,
        create_activation_matching,
        modify_model_output_intermediate_tensors,
    )

    nodes = onnx.load(str(fp32_path)).graph.node
    producer = {o: n for n in nodes for o in n.output}
    with tempfile.TemporaryDirectory() as tmp:
        aug_f, aug_q = Path(tmp) / "f.onnx", Path(tmp) / "q.onnx"
        modify_model_output_intermediate_tensors(str(fp32_path), str(aug_f))
        modify_model_output_intermediate_tensors(str(int8_path), str(aug_q))
        n = min(samples, len(images))
        geo = None if geometry is None else geometry[:n]
        acts_f = collect_activations(str(aug_f), ArrayReader(images[:n], obj_index[:n], geometry=geo))
        acts_q = collect_activations(str(aug_q), ArrayReader(images[:n], obj_index[:n], geometry=geo))
    errors = compute_activation_error(create_activation_matching(acts_q, acts_f))
    worst: dict[str, float] = {}
    for tensor, err in errors.items():
        node = _quantized_source(producer, tensor)
        if node is not None and "qdq_err" in err and np.isfinite(err["qdq_err"]):
            worst[node] = min(worst.get(node, np.inf), float(err["qdq_err"]))
    return sorted(worst.items(), key=lambda x: x[1])


def _quantized_source(producer: dict, tensor: str, hops: int = 3) -> str | None:
    """The Conv/MatMul/Gemm whose output reaches `tensor` through activations like Relu.

    QDQ pairs sit after the fused activation, so the damaged tensor is often a Relu's output;
    falling back means keeping the Conv that feeds it float.
    """
    for _ in range(hops + 1):
        node = producer.get(tensor)
        if node is None:
            return None
        if node.op_type in QUANTIZED_OPS:
            return node.name
        if not node.input:
            return None
        tensor = node.input[0]
    return None


def quantize_with_accuracy_control(
    fp32_path: Path, out_path: Path, images: np.ndarray, obj_index: np.ndarray,
    evaluate: Evaluator, max_drop: float, method: str = "mse", step: int = 2,
    max_trials: int = 12, reduce_range: bool = False, weights: str = "portable",
    geometry: np.ndarray | None = None, rounding: str = "sequential", float_adds: bool = True,
    float_boundaries: bool = True,
) -> AccuracyAwareResult:
    """See module doc. `max_drop` in accuracy points (percent); `geometry`: the calibration
    crops' (N, 3) geometry, for a model that reads it. Every trial quantizes the model again,
    with `rounding`: the default sequential rounding costs minutes per trial on the edge model,
    "gptq" seconds. The activation ranges (`method="mse"`) are fitted once, for every trial."""
    scratch = tempfile.TemporaryDirectory()
    ranges_cache = Path(scratch.name) / "ranges.json"

    def quantize(exclude: list[str]) -> QuantizeResult:
        return quantize_int8(fp32_path, out_path, images, obj_index, method, exclude,
                             reduce_range=reduce_range, weights=weights, geometry=geometry,
                             rounding=rounding, float_adds=float_adds,
                             float_boundaries=float_boundaries, ranges_cache=ranges_cache)

    with scratch:
        return _fall_back_until_within_budget(fp32_path, out_path, images, obj_index, evaluate,
                                              max_drop, step, max_trials, geometry, quantize)


def _fall_back_until_within_budget(fp32_path: Path, out_path: Path, images: np.ndarray,
                                   obj_index: np.ndarray, evaluate: Evaluator, max_drop: float,
                                   step: int, max_trials: int, geometry: np.ndarray | None,
                                   quantize: Callable[[list[str]], QuantizeResult]) -> AccuracyAwareResult:
    fp32_acc = evaluate(fp32_path)
    exclude = list(default_float_nodes(fp32_path))
    res = quantize(exclude)
    acc = evaluate(out_path)
    trials = [{"excluded": len(exclude), "accuracy": acc}]
    fell_back: list[str] = []
    ranking = None
    while fp32_acc - acc > max_drop and len(trials) <= max_trials:
        if ranking is None:
            ranking = [n for n, _ in rank_by_quantization_error(fp32_path, out_path, images, obj_index,
                                                                 geometry=geometry) if n not in exclude]
        if not ranking:
            break
        batch, ranking = ranking[:step], ranking[step:]
        fell_back += batch
        exclude += batch
        res = quantize(exclude)
        acc = evaluate(out_path)
        trials.append({"excluded": len(exclude), "accuracy": acc, "fell_back": batch})
    return AccuracyAwareResult(res, fp32_acc, acc, fell_back, trials)
