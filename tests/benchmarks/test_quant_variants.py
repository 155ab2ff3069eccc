"""benchmarks.quant_variants: every variant starts from the shipped file's activation ranges."""

import torch

from benchmarks.quant_variants import export_report_method, variants
from export.onnx_export import export_onnx
from poselectr.config import make_config
from poselectr.models import build_model
from runtime.metadata import ModelMetadata, ObjectInfo


def test_every_variant_changes_one_thing_from_the_given_ranges(tmp_path):
    cfg = make_config("edge", input_size=64, dim=32, heads=2, head_hidden=32)
    torch.manual_seed(0)
    fp32 = tmp_path / "m.onnx"
    export_onnx(build_model(cfg.model).eval(),
                ModelMetadata(input_size=64, objects=(ObjectInfo(1, "a", 0.1, False, (0,) * 3, (1,) * 3),)), fp32)
    for method, other in (("mse", "minmax"), ("minmax", "mse")):  # the edge file, the LM-O file
        table = variants(fp32, method)
        assert table["shipped"]["kwargs"] is None and method in table["shipped"]["doc"]
        assert table["other-ranges"]["kwargs"] == {"method": other}
        rest = {n: v["kwargs"] for n, v in table.items() if n not in ("shipped", "other-ranges")}
        assert len(rest) >= 10 and all(kw["method"] == method for kw in rest.values()), rest


def test_the_shipped_files_report_names_their_ranges(tmp_path):
    """quant_variants refuses a --calib-method other than the --int8 file's own: the shipped LM-O
    file (minmax) and the edge file (mse) say which in their export reports."""
    from pathlib import Path

    assets = Path(__file__).resolve().parents[2] / "poselectr" / "assets"
    assert export_report_method(assets / "lmo.int8.onnx") == "minmax"
    assert export_report_method(assets / "edge.int8.onnx") == "mse"
    assert export_report_method(tmp_path / "none.int8.onnx") is None
