"""The accuracy-aware loop falls nodes back to float until the drop is within budget."""

import numpy as np
import onnx
import torch

from export.accuracy_aware import quantize_with_accuracy_control
from export.onnx_export import export_onnx
from poselectr.config import make_config
from poselectr.models import build_model
from runtime.metadata import ModelMetadata, ObjectInfo


def _float_convs(path):
    proto = onnx.load(str(path))
    dq = {o for n in proto.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    return sum(1 for n in proto.graph.node if n.op_type == "Conv" and not set(n.input) & dq)


def _tiny_export(tmp_path, seed: int):
    """A tiny random-weight model exported to fp32 ONNX, and 8 random calibration crops."""
    cfg = make_config("edge", input_size=64, dim=32, heads=2, head_hidden=32)
    torch.manual_seed(seed)
    meta = ModelMetadata(input_size=64, objects=(ObjectInfo(1, "a", 0.1, False, (0,) * 3, (1,) * 3),))
    fp32 = tmp_path / "m.onnx"
    export_onnx(build_model(cfg.model).eval(), meta, fp32)
    return fp32, np.random.default_rng(0).normal(size=(8, 3, 64, 64)).astype(np.float32)


def test_falls_back_worst_nodes_until_within_budget(tmp_path):
    fp32, imgs = _tiny_export(tmp_path, seed=0)

    # A stand-in metric: every conv left quantized beyond the first 10 costs one point. The
    # loop must keep falling back until 10 or fewer remain quantized.
    n_convs = sum(1 for n in onnx.load(str(fp32)).graph.node if n.op_type == "Conv")

    def evaluate(path):
        if path == fp32:
            return 50.0
        return 50.0 - max(0, n_convs - _float_convs(path) - 10)

    res = quantize_with_accuracy_control(fp32, tmp_path / "m.int8.onnx", imgs,
                                         np.zeros(8, np.int64), evaluate, max_drop=0.0, step=3,
                                         max_trials=20)
    assert res.drop <= 0.0
    assert len(res.fell_back) >= n_convs - 10 and len(res.trials) >= 2
    assert _float_convs(tmp_path / "m.int8.onnx") >= n_convs - 10
    assert res.trials[0]["accuracy"] < 50.0  # the first, fully quantized attempt was over budget


def test_the_worst_nodes_fall_back_first(tmp_path, monkeypatch):
    import export.accuracy_aware as aa
    from export.accuracy_aware import rank_by_quantization_error
    from export.quantize import default_float_nodes, quantize_int8

    fp32, imgs = _tiny_export(tmp_path, seed=1)
    idx = np.zeros(8, np.int64)
    full = tmp_path / "full.int8.onnx"
    quantize_int8(fp32, full, imgs, idx, "minmax", list(default_float_nodes(fp32)))
    ranking = rank_by_quantization_error(fp32, full, imgs, idx)
    sqnr = [s for _, s in ranking]
    assert len(ranking) >= 4 and sqnr == sorted(sqnr)  # worst (lowest SQNR) first
    worst = [n for n, _ in ranking[:4]]

    kept_float: list[list[str]] = []  # what each quantization the loop ran was told to exclude

    def spy(*args, **kwargs):
        kept_float.append(list(args[5]))
        return quantize_int8(*args, **kwargs)

    monkeypatch.setattr(aa, "quantize_int8", spy)

    def evaluate(path):  # a metric that only the 4 worst nodes hurt, one point each
        return 50.0 if path == fp32 else 50.0 - len(set(worst) - set(kept_float[-1]))

    res = quantize_with_accuracy_control(fp32, tmp_path / "m.int8.onnx", imgs, idx, evaluate,
                                         max_drop=0.0, step=2, max_trials=5)
    assert res.fell_back == worst and res.drop == 0.0  # two trials of two nodes, worst first


def test_drift_budget_scores_pose_drift_against_fp32(small_bop, tmp_path):
    """`export --max-drift-mm` runs the same loop on minus the mean ADD between the file's
    poses and fp32's: zero for fp32 (and any file computing the same), positive drift for int8."""
    import shutil

    from export.commands.export import onnx_drift_evaluator
    from export.quantize import quantize_int8

    cfg = make_config("edge", num_objects=3, input_size=64, dim=32, heads=2, head_hidden=32)
    torch.manual_seed(2)
    objects = tuple(ObjectInfo(i, n, 0.1, False, (-0.05,) * 3, (0.1,) * 3)
                    for i, n in ((1, "block"), (2, "can"), (3, "ell")))
    fp32 = tmp_path / "m.onnx"
    export_onnx(build_model(cfg.model).eval(), ModelMetadata(input_size=64, objects=objects), fp32)
    evaluate = onnx_drift_evaluator(small_bop, "test", 12, fp32)
    assert evaluate(fp32) == 0.0
    same = tmp_path / "copy.onnx"
    shutil.copy(fp32, same)
    assert evaluate(same) == 0.0
    imgs = np.random.default_rng(0).normal(size=(8, 3, 64, 64)).astype(np.float32)
    int8 = tmp_path / "m.int8.onnx"
    quantize_int8(fp32, int8, imgs, np.arange(8) % 3, "minmax")
    drift_mm = -evaluate(int8)
    assert np.isfinite(drift_mm) and drift_mm > 1e-4  # random weights: small, never zero


def test_the_activation_ranges_are_fitted_once_for_every_trial(tmp_path, monkeypatch):
    """Trials differ in their float nodes only, and the MSE ranges do not depend on those: the
    loop fits them once, and a file quantized from the kept ranges is the one fitted afresh."""
    import export.quantize as quantize
    from export.quantize import default_float_nodes, quantize_int8

    fp32, imgs = _tiny_export(tmp_path, seed=3)
    idx = np.zeros(8, np.int64)
    fits = []
    fit = quantize.mse_ranges

    def counted(*args, **kwargs):
        fits.append(1)
        return fit(*args, **kwargs)

    monkeypatch.setattr(quantize, "mse_ranges", counted)
    res = quantize_with_accuracy_control(fp32, tmp_path / "m.int8.onnx", imgs, idx,
                                         lambda path: 50.0 if path == fp32 else 40.0,
                                         max_drop=0.0, step=2, max_trials=3)
    assert len(res.trials) == 4 and len(fits) == 1

    exclude = list(default_float_nodes(fp32))
    cache = tmp_path / "ranges.json"
    kw = {"rounding": "nearest", "ranges_cache": cache}
    quantize_int8(fp32, tmp_path / "a.onnx", imgs, idx, "mse", exclude, **kw)  # writes the cache
    quantize_int8(fp32, tmp_path / "b.onnx", imgs, idx, "mse", exclude, **kw)  # reads it
    quantize_int8(fp32, tmp_path / "c.onnx", imgs, idx, "mse", exclude, rounding="nearest")
    assert cache.exists() and len(fits) == 3
    assert (tmp_path / "b.onnx").read_bytes() == (tmp_path / "c.onnx").read_bytes()


def test_a_ranges_cache_of_other_crops_is_fitted_again(tmp_path, monkeypatch):
    """A cache file is only reused for the model, crops and op types it was fitted on."""
    import export.quantize as quantize
    from export.quantize import default_float_nodes, quantize_int8

    fp32, imgs = _tiny_export(tmp_path, seed=4)
    idx = np.zeros(8, np.int64)
    fits = []
    fit = quantize.mse_ranges
    monkeypatch.setattr(quantize, "mse_ranges", lambda *a, **k: fits.append(1) or fit(*a, **k))
    exclude = list(default_float_nodes(fp32))
    cache = tmp_path / "ranges.json"
    quantize_int8(fp32, tmp_path / "a.onnx", imgs, idx, "mse", exclude, rounding="nearest", ranges_cache=cache)
    other = imgs[::-1] * 0.5  # other calibration crops, the same cache path
    quantize_int8(fp32, tmp_path / "b.onnx", other, idx, "mse", exclude, rounding="nearest", ranges_cache=cache)
    quantize_int8(fp32, tmp_path / "c.onnx", other, idx, "mse", exclude, rounding="nearest")
    assert len(fits) == 3
    assert (tmp_path / "b.onnx").read_bytes() == (tmp_path / "c.onnx").read_bytes()
