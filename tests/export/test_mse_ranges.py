"""MSE activation ranges: each tensor's range clipped where its own rounding error is least."""

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.mse_ranges import SHRINK, Histogram, mse_range, round_trip
from export.quantize import quantize_int8
from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT

SIZE = 16


def _mse(values, lo, hi):
    return float(np.mean((round_trip(values, lo, hi) - values) ** 2))


def test_round_trip_is_onnx_runtimes_quantize_dequantize():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=4000) * 2, [-3.0, 7.5, 0.0]]).astype(np.float32)
    lo, hi = -1.7, 5.3
    scale = np.float32((hi - lo) / 255)
    zp = np.uint8(np.round(-lo / scale))
    graph = helper.make_graph(
        [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["q"]),
         helper.make_node("DequantizeLinear", ["q", "s", "z"], ["y"])], "qdq",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [x.size])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [x.size])],
        [numpy_helper.from_array(np.array(scale), "s"), numpy_helper.from_array(np.array(zp), "z")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    y = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    np.testing.assert_allclose(round_trip(x, lo, hi), y, atol=1e-5)


def test_a_long_tail_is_clipped_and_the_error_falls():
    x = np.abs(np.random.default_rng(1).standard_t(3, size=100_000))  # ReLU-like, heavy-tailed
    lo, hi = mse_range(x)
    assert lo == 0.0 and hi < 0.95 * x.max()
    assert _mse(x, lo, hi) < 0.95 * _mse(x, 0.0, x.max())
    # a few far outliers cost more clipped than kept at 8 bits: MSE keeps them, unlike a percentile
    y = np.concatenate([np.abs(np.random.default_rng(2).normal(size=100_000)), [60.0] * 5])
    assert mse_range(y)[1] > 50.0


def test_a_sample_is_searched_over_fractions_of_the_whole_tensors_bounds():
    """The calibration keeps a sample of each tensor: its range is still a fraction of the whole
    tensor's MinMax bound, not of the sample's (whose extremes are usually missing)."""
    x = np.abs(np.random.default_rng(5).normal(size=10_000))
    lo, hi = mse_range(x, (-0.5, 7.0))
    assert -0.5 <= lo <= 0.0 and np.isclose(7.0 * SHRINK, hi).any() and np.isclose(-0.5 * SHRINK, lo).any()
    assert not np.isclose(x.max() * SHRINK, hi).any()


def test_a_uniform_tensor_keeps_nearly_its_whole_range():
    x = np.random.default_rng(2).uniform(0.0, 6.0, 100_000)
    lo, hi = mse_range(x)
    assert lo == 0.0 and hi >= 0.97 * x.max()


def test_a_signed_tensor_gets_each_side_and_is_never_worse_than_minmax():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(size=50_000) * 0.5, rng.standard_t(2, size=50_000) * 3.0])
    lo, hi = mse_range(x)
    assert x.min() < lo < 0.0 < hi < x.max()
    assert _mse(x, lo, hi) <= _mse(x, x.min(), x.max())
    const = np.full(100, 2.5)  # one value: nothing to clip, still a valid range
    assert mse_range(const) == (0.0, 2.5)


def test_the_histogram_measures_the_error_of_every_value():
    """A tensor's histogram (bin means, counts) gives the same round-trip error as all its
    values, for ranges that clip and ranges that do not, and the same MSE range."""
    rng = np.random.default_rng(9)
    x = np.concatenate([np.maximum(rng.standard_t(3, size=200_000), 0.0),  # ReLU: a spike at 0
                        -0.2 * np.abs(rng.normal(size=50_000))])
    hist = Histogram(x.min(), x.max())
    for part in np.array_split(x, 7):  # added batch by batch, as the calibration crops come
        hist.add(part.astype(np.float32))
    points, counts = hist.points()
    assert counts.sum() == x.size
    for lo, hi in [(x.min(), x.max()), (0.5 * x.min(), 0.3 * x.max()), (-0.05, 4.0)]:
        exact = _mse(x.astype(np.float32).astype(np.float64), lo, hi)
        assert np.average((round_trip(points, lo, hi) - points) ** 2, weights=counts) == pytest.approx(exact, rel=0.01)
    assert mse_range(points, (x.min(), x.max()), weights=counts) == pytest.approx(mse_range(x), rel=0.011)
    unweighted = mse_range(points, (x.min(), x.max()))
    assert unweighted[1] > 1.1 * mse_range(x)[1]  # the counts are what the range rests on


def test_a_tensor_of_one_value_has_one_bin():
    hist = Histogram(0.0, 0.0)
    hist.add(np.zeros((2, 5)))
    points, counts = hist.points()
    assert points.tolist() == [0.0] and counts.tolist() == [10]
    assert mse_range(points, (0.0, 0.0), weights=counts) == (0.0, 0.0)


def test_a_tensor_with_nan_or_inf_is_a_clear_error():
    """One NaN would put every candidate range's error at NaN, and the first (5% of the range)
    would be kept: the calibration stops and names the tensor instead."""
    from runtime.errors import PoselectrError

    hist = Histogram(0.0, 4.0, name="/conv1/Conv_output_0")
    for bad in (np.nan, np.inf):
        with pytest.raises(PoselectrError, match="NaN or inf in '/conv1/Conv_output_0'"):
            hist.add(np.array([0.0, 1.0, bad], np.float32))
    assert hist.counts.sum() == 0
    with pytest.raises(PoselectrError, match="NaN or inf"):
        Histogram(float("nan"), 4.0)


def _conv_model(write, path, rng):
    """image (N,3,16,16) -> 3x3 conv (16) -> Relu -> 3x3 conv (12) -> mean -> (N,12)."""
    w1 = rng.normal(size=(16, 3, 3, 3)) * 0.3
    w2 = rng.normal(size=(12, 16, 3, 3)) * 0.1
    nodes = [
        helper.make_node("Conv", [INPUT_IMAGE, "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "w2", "b2"], ["c2"], name="conv2", pads=[1, 1, 1, 1]),
        helper.make_node("ReduceMean", ["c2"], ["g"], name="pool", axes=[2, 3], keepdims=0),
    ]
    write(path, nodes, "g", [numpy_helper.from_array(w1.astype(np.float32), "w1"),
                             numpy_helper.from_array(np.full(16, 0.1, np.float32), "b1"),
                             numpy_helper.from_array(w2.astype(np.float32), "w2"),
                             numpy_helper.from_array(np.linspace(-0.2, 0.2, 12).astype(np.float32), "b2")],
          SIZE)


def _relu_range(path) -> tuple[float, float]:
    """(lo, hi) of conv1's (Relu-folded) output's uint8 grid in the int8 file."""
    proto = onnx.load(str(path))
    inits = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    producer = {o: n for n in proto.graph.node for o in n.output}
    (q,) = [n for n in proto.graph.node if n.op_type == "QuantizeLinear"
            and producer[n.input[0]].name.startswith(("conv1", "relu1"))]
    scale, zp = float(inits[q.input[1]]), float(inits[q.input[2]])
    return -zp * scale, (255 - zp) * scale


def test_the_int8_file_takes_the_mse_ranges_and_they_round_its_tensors_closer(tmp_path, pose_graph):
    """quantize_int8(method="mse") puts `mse_range`'s range on each activation: on the
    calibration crops, heavy-tailed here, the tensor's round trip is closer than MinMax's."""
    from export.gptq import probe_session

    rng = np.random.default_rng(4)
    fp32 = tmp_path / "m.onnx"
    _conv_model(pose_graph, fp32, rng)
    calib = rng.standard_t(2, size=(64, 3, SIZE, SIZE)).astype(np.float32)
    files = {m: quantize_int8(fp32, tmp_path / f"{m}.int8.onnx", calib, np.zeros(64, np.int64), m,
                              exclude=[], rounding="nearest").path for m in ("minmax", "mse")}
    sess = probe_session(onnx.load(str(fp32)), ["r1"])
    zero = np.zeros(1, np.int64)
    relu = np.concatenate([sess.run(["r1"], {INPUT_IMAGE: calib[i:i + 1], INPUT_OBJECT: zero})[0].ravel()
                           for i in range(len(calib))])
    ranges = {m: _relu_range(p) for m, p in files.items()}
    assert ranges["minmax"][1] == pytest.approx(relu.max(), rel=1e-3)
    assert ranges["mse"][1] < 0.95 * ranges["minmax"][1]
    assert ranges["mse"][1] == pytest.approx(mse_range(relu)[1], rel=0.011)  # every value's, or a neighbour
    assert _mse(relu, *ranges["mse"]) < 0.95 * _mse(relu, *ranges["minmax"])


def test_the_ranges_do_not_depend_on_the_process(tmp_path, pose_graph):
    """The same export twice gives the same file: string hashing changes per process, and with
    it the order the calibrator lists its tensors in; each tensor's sample must not follow it."""
    import os
    import subprocess
    import sys

    rng = np.random.default_rng(6)
    fp32 = tmp_path / "m.onnx"
    _conv_model(pose_graph, fp32, rng)
    np.save(tmp_path / "calib.npy", rng.standard_t(2, size=(16, 3, SIZE, SIZE)).astype(np.float32))
    code = ("import sys, numpy as np; from export.quantize import quantize_int8; "
            "quantize_int8(sys.argv[1], sys.argv[2], np.load(sys.argv[3]), np.zeros(16, np.int64), 'mse', "
            "exclude=[], rounding='nearest')")
    outs = []
    for hash_seed in ("1", "2", "3"):
        out = tmp_path / f"q{hash_seed}.onnx"
        subprocess.run([sys.executable, "-c", code, str(fp32), str(out), str(tmp_path / "calib.npy")],
                       check=True, env={**os.environ, "PYTHONHASHSEED": hash_seed})
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] == outs[2]


def test_the_ranges_do_not_depend_on_the_calibrators_tensor_order(tmp_path, pose_graph, monkeypatch):
    """The same ranges whatever order ONNX Runtime's calibrator lists its tensors in."""
    import onnxruntime.quantization.calibrate as calibrate

    from export.mse_ranges import mse_ranges
    from export.quantize import OP_TYPES_TO_QUANTIZE, ArrayReader

    rng = np.random.default_rng(7)
    fp32 = tmp_path / "m.onnx"
    _conv_model(pose_graph, fp32, rng)
    calib = rng.standard_t(2, size=(64, 3, SIZE, SIZE)).astype(np.float32)

    def ranges(order):
        create = calibrate.create_calibrator

        def reordered(*args, **kwargs):
            calibrator = create(*args, **kwargs)
            compute = calibrator.compute_data

            def listed():
                data = compute()
                return calibrate.TensorsData(data.calibration_method,
                                             {k: data.data[k] for k in order(list(data.data))})
            calibrator.compute_data = listed
            return calibrator
        monkeypatch.setattr(calibrate, "create_calibrator", reordered)
        reader = ArrayReader(calib, np.zeros(64, np.int64))
        found = mse_ranges(fp32, reader, tmp_path, tmp_path / "c.json", list(OP_TYPES_TO_QUANTIZE))
        monkeypatch.undo()
        return found

    forward, backward = ranges(lambda names: names), ranges(lambda names: names[::-1])
    assert len(forward) >= 3 and forward == backward


def test_mse_refuses_options_that_change_the_grid(tmp_path, pose_graph):
    from runtime.errors import PoselectrError

    fp32 = tmp_path / "m.onnx"
    _conv_model(pose_graph, fp32, np.random.default_rng(8))
    calib = np.zeros((4, 3, SIZE, SIZE), np.float32)
    for option in ("ActivationSymmetric", "SmoothQuant"):
        with pytest.raises(PoselectrError, match="asymmetric activation ranges"):
            quantize_int8(fp32, tmp_path / "x.onnx", calib, np.zeros(4, np.int64), "mse",
                          extra_options={option: True})
