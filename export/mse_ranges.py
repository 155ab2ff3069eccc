"""Activation ranges that minimise each tensor's own int8 rounding error (`--calib-method mse`).

MinMax gives a uint8 activation the whole range the calibration crops reach, however few values
reach its far end, and its step is that range over 255 for every value. Clipping a sparse tail
trades a few clipping errors for a finer step everywhere else. This picks, per tensor, the
range [lo, hi] (lo <= 0 <= hi, as ONNX Runtime's asymmetric uint8 needs) with the least mean
squared error between the tensor and its quantize-dequantize round trip on the calibration
crops, searched over fractions of the MinMax range, and hands the ranges to ONNX Runtime's
quantizer as its calibration cache.
At 8 bits the optimum clips little (a heavy-tailed tensor keeps ~0.9 of its maximum, and a few
far outliers are kept whole: clipping them costs more than the coarser step), but it clips
every tensor with both signs: on the trained edge model those 42 of 66 activation steps shrank
(0.62-1.00x; the non-negative ReLU6 / ReLU outputs, at [0, 6] and [0, 1], kept theirs) and
the int8 file's mean ADD drift from PyTorch fell from 1.38 to 1.23 mm on 1,500 validation crops
(docs/RESULTS.md). The error is estimated on a random sample of each tensor; two samples gave
1.17 and 1.23 mm, so the estimate is that noisy.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

# fractions of the MinMax bound tried for each side: fine near 1, where most optima lie
SHRINK = np.unique(np.concatenate([np.linspace(0.05, 0.5, 10), np.linspace(0.5, 1.0, 51)]))
SAMPLES_PER_TENSOR = 262_144  # random values kept per tensor across the calibration crops


def round_trip(values: np.ndarray, lo: float, hi: float, levels: int = 256) -> np.ndarray:
    """`values` quantized to uint8 on [lo, hi] and dequantized, as ONNX Runtime does.

    Args:
        values: (...) float values.
        lo, hi: the range, lo <= 0 <= hi; scale (hi - lo) / (levels - 1), integer zero point.
    Returns:
        (...) the dequantized values, float64.
    """
    if hi <= lo:
        return np.zeros(values.shape)
    scale = (hi - lo) / (levels - 1)
    zero_point = np.clip(np.round(-lo / scale), 0, levels - 1)
    q = np.clip(np.round(values / scale) + zero_point, 0, levels - 1)
    return (q - zero_point) * scale


def _error(values: np.ndarray, lo: float, hi: float) -> float:
    return float(np.mean((round_trip(values, lo, hi) - values) ** 2))


def mse_range(values: np.ndarray, bounds: tuple[float, float] | None = None,
              rounds: int = 3) -> tuple[float, float]:
    """The uint8 range [lo, hi] with the least quantization MSE over `values`.

    Each bound is searched over `SHRINK` fractions of the MinMax bound; with both signs present,
    the two are searched in turn, `rounds` times. The MinMax range itself is a candidate.
    The error is measured on `values` only: a sample that lacks the tensor's rare extremes
    also lacks their clipping error, so it clips a little more than the whole tensor would.

    Args:
        values: (N,) float samples of the tensor.
        bounds: the whole tensor's MinMax range (min, max) where `values` are a sample of it,
            whose fractions are searched; None: that of `values`.
    Returns:
        (lo, hi), lo <= 0 <= hi.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    lo0, hi0 = bounds if bounds is not None else (float(values.min(initial=0.0)), float(values.max(initial=0.0)))
    lo0, hi0 = min(lo0, 0.0), max(hi0, 0.0)
    lo, hi = lo0, hi0
    for _ in range(rounds if lo0 < 0 < hi0 else 1):
        if hi0 > 0:
            hi = min((hi0 * f for f in SHRINK), key=lambda h: _error(values, lo, h))
        if lo0 < 0:
            lo = min((lo0 * f for f in SHRINK), key=lambda v: _error(values, v, hi))
    return lo, hi


def mse_ranges(model: Path, reader, tmp: Path, cache: Path, op_types: list[str],
               samples: int = SAMPLES_PER_TENSOR, seed: int = 0) -> dict[str, tuple[float, float]]:
    """MSE ranges of every tensor ONNX Runtime's calibrator would range, written as its cache.

    Args:
        model: the float model to be quantized (after `quant_pre_process`).
        reader: an ONNX Runtime CalibrationDataReader of the calibration feeds; read twice
            (rewound in between): once by ONNX Runtime's calibrator, for the names of the
            tensors it ranges (its MinMax ranges are not used), once for their values.
        tmp: a scratch folder for the calibrator's augmented model.
        cache: the calibration cache to write (pass it to quantize_static).
        op_types: the op types being quantized (the calibrator ranges their tensors).
        samples: values kept per tensor, drawn uniformly from every batch.
    Returns:
        {tensor name: (lo, hi)}.
    """
    import onnx
    from onnxruntime.quantization.calibrate import (
        CalibrationMethod,
        TensorData,
        TensorsData,
        create_calibrator,
        save_tensors_data,
    )

    from export.gptq import probe_session

    calibrator = create_calibrator(model, op_types, augmented_model_path=str(tmp / "augmented.onnx"),
                                   calibrate_method=CalibrationMethod.MinMax,
                                   extra_options={"symmetric": False})
    calibrator.collect_data(reader)
    names = list(calibrator.compute_data().data)
    del calibrator  # its session, before the probe's
    reader.rewind()
    session = probe_session(onnx.load(str(model)), names)
    feeds = list(iter(reader.get_next, None))
    # one stream per tensor, seeded by its name: the calibrator lists its tensors in an order
    # that changes from process to process, and the ranges must not
    rngs = {n: np.random.default_rng([seed, zlib.crc32(n.encode())]) for n in names}
    per_feed = max(1, samples // max(len(feeds), 1))
    kept: dict[str, list[np.ndarray]] = {n: [] for n in names}
    bounds = dict.fromkeys(names, (0.0, 0.0))
    for feed in feeds:
        for name, value in zip(names, session.run(names, feed)):
            flat = np.asarray(value, dtype=np.float32).ravel()
            kept[name].append(flat[rngs[name].integers(0, flat.size, min(per_feed, flat.size))])
            lo, hi = bounds[name]
            bounds[name] = (min(lo, float(flat.min())), max(hi, float(flat.max())))
    ranges = {n: mse_range(np.concatenate(v), bounds[n]) for n, v in kept.items() if v}
    save_tensors_data(TensorsData(CalibrationMethod.MinMax, {
        n: TensorData(lowest=np.float32(lo), highest=np.float32(hi)) for n, (lo, hi) in ranges.items()}),
        cache)
    return ranges
