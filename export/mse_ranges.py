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
nearly every tensor with both signs: on the trained edge model 41 of 66 activation steps shrank
(0.61-0.92x, median 0.77x; the 24 non-negative ReLU6 / ReLU outputs, at [0, 6] and [0, 1], and
one signed tensor kept theirs) and
the int8 file's mean ADD drift from PyTorch fell from 1.38 to 1.17 mm on 1,500 validation crops
(docs/RESULTS.md).
The error is measured on every value of every calibration crop, through a fine histogram of each
tensor over its MinMax range (`BINS` bins, each held as its count and the mean of its values: a
bin is 1/128 of the coarsest step, so the histogram's error is the exact error to well under
1%). An earlier version measured it on a random sample of each tensor, and two samples gave
1.17 and 1.23 mm: the exact error makes the file a function of the calibration crops alone.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from runtime.errors import PoselectrError

# fractions of the MinMax bound tried for each side: fine near 1, where most optima lie
SHRINK = np.unique(np.concatenate([np.linspace(0.05, 0.5, 10), np.linspace(0.5, 1.0, 51)]))
BINS = 1 << 15  # histogram bins per tensor over its MinMax range: 128 per step of the full range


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


def _error(values: np.ndarray, lo: float, hi: float, weights: np.ndarray | None) -> float:
    return float(np.average((round_trip(values, lo, hi) - values) ** 2, weights=weights))


def mse_range(values: np.ndarray, bounds: tuple[float, float] | None = None,
              weights: np.ndarray | None = None, rounds: int = 3) -> tuple[float, float]:
    """The uint8 range [lo, hi] with the least quantization MSE over `values`.

    Each bound is searched over `SHRINK` fractions of the MinMax bound; with both signs present,
    the two are searched in turn, `rounds` times. The MinMax range itself is a candidate.

    Args:
        values: (N,) float values of the tensor, or the points of its histogram.
        bounds: the whole tensor's MinMax range (min, max), whose fractions are searched;
            None: that of `values`.
        weights: (N,) how many of the tensor's values each of `values` stands for (a
            histogram's counts); None: one each.
    Returns:
        (lo, hi), lo <= 0 <= hi.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    lo0, hi0 = bounds if bounds is not None else (float(values.min(initial=0.0)), float(values.max(initial=0.0)))
    lo0, hi0 = min(lo0, 0.0), max(hi0, 0.0)
    lo, hi = lo0, hi0
    for _ in range(rounds if lo0 < 0 < hi0 else 1):
        if hi0 > 0:
            hi = min((hi0 * f for f in SHRINK), key=lambda h: _error(values, lo, h, weights))
        if lo0 < 0:
            lo = min((lo0 * f for f in SHRINK), key=lambda v: _error(values, v, hi, weights))
    return lo, hi


def _non_finite(name: str) -> str:
    return (f"the fp32 model computes NaN or inf in {name!r} on the calibration crops, so no int8 "
            "range fits it: check the checkpoint (does `poselectr eval` give finite poses?) and "
            "that the calibration crops are preprocessed as the runtime does")


def ranges_key(model: Path, feeds: list[np.ndarray | None], op_types: list[str]) -> str:
    """sha256 hex digest of what the MSE ranges depend on: the float model's bytes, the
    calibration feeds' bytes (crops, object indices, geometry), the op types and the search
    (`BINS`, `SHRINK`), so a ranges cache is only reused for the same inputs."""
    h = hashlib.sha256(b"poselectr-mse-ranges-v1")
    h.update(Path(model).read_bytes())
    for array in feeds:
        h.update(b"-" if array is None else np.ascontiguousarray(array).tobytes() + str(array.shape).encode())
    h.update(",".join(sorted(op_types)).encode())
    h.update(str(BINS).encode() + SHRINK.tobytes())
    return h.hexdigest()


class Histogram:
    """A tensor's values over [lo, hi] as `bins` equal bins, each its count and its values' sum.

    Finite values outside [lo, hi] (the calibrator's bounds, from another session: equal up to
    float rounding) go to the end bins; NaN or inf is refused, since it would poison every
    candidate's error (and with it the range picked).
    """

    def __init__(self, lo: float, hi: float, bins: int = BINS, name: str = "tensor"):
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise PoselectrError(_non_finite(name))
        self.lo, self.hi, self.bins, self.name = float(lo), float(hi), bins, name
        self.counts = np.zeros(bins)
        self.sums = np.zeros(bins)

    def add(self, values: np.ndarray) -> None:
        """Adds (...) float values."""
        flat = np.asarray(values, dtype=np.float64).ravel()
        if not np.isfinite(flat).all():
            raise PoselectrError(_non_finite(self.name))
        if self.hi <= self.lo:  # one value everywhere: one bin
            index = np.zeros(flat.size, np.int64)
        else:
            index = np.clip(((flat - self.lo) * (self.bins / (self.hi - self.lo))).astype(np.int64),
                            0, self.bins - 1)
        self.counts += np.bincount(index, minlength=self.bins)
        self.sums += np.bincount(index, weights=flat, minlength=self.bins)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """(M,) the mean value of each occupied bin and (M,) its count."""
        occupied = self.counts > 0
        return self.sums[occupied] / self.counts[occupied], self.counts[occupied]


def mse_ranges(model: Path, reader, tmp: Path, cache: Path, op_types: list[str],
               bins: int = BINS) -> dict[str, tuple[float, float]]:
    """MSE ranges of every tensor ONNX Runtime's calibrator would range, written as its cache.

    Args:
        model: the float model to be quantized (after `quant_pre_process`).
        reader: an ONNX Runtime CalibrationDataReader of the calibration feeds; read twice
            (rewound in between): once by ONNX Runtime's calibrator, for the names of the
            tensors it ranges and their MinMax bounds, once for their values.
        tmp: a scratch folder for the calibrator's augmented model.
        cache: the calibration cache to write (pass it to quantize_static).
        op_types: the op types being quantized (the calibrator ranges their tensors).
        bins: histogram bins per tensor.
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
    bounds = {name: (min(float(np.min(data.range_value[0])), 0.0), max(float(np.max(data.range_value[1])), 0.0))
              for name, data in calibrator.compute_data().data.items()}
    del calibrator  # its session, before the probe's
    reader.rewind()
    names = sorted(bounds)
    session = probe_session(onnx.load(str(model)), names)
    histograms = {n: Histogram(*bounds[n], bins, name=n) for n in names}
    for feed in iter(reader.get_next, None):
        for name, value in zip(names, session.run(names, feed)):
            histograms[name].add(value)
    ranges = {}
    for name, histogram in histograms.items():
        points, counts = histogram.points()
        ranges[name] = mse_range(points, bounds[name], weights=counts)
    save_tensors_data(TensorsData(CalibrationMethod.MinMax, {
        n: TensorData(lowest=np.float32(lo), highest=np.float32(hi)) for n, (lo, hi) in ranges.items()}),
        cache)
    return ranges
