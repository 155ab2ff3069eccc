"""SIGKILL `poselectr export` in the middle of writing a model or its report: nothing half-written
is ever left under a final name, and what is there loads in the runtime."""

from __future__ import annotations

import json
import os
import stat

import pytest

from runtime.session import PoseSession


def _final_files(folder):
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))


@pytest.mark.parametrize("point, int8, expected", [
    # 64 KiB into the fp32 model: there must be no edge.onnx at all
    ({"name": "edge.onnx", "nth": 1, "after_bytes": 1 << 16}, False, []),
    # 1 MiB into the int8 model: the fp32 model (re-stamped with the calibration hash) is whole
    ({"name": "edge.int8.onnx", "nth": 1, "after_bytes": 1 << 20}, True, ["edge.onnx"]),
    # inside the report, after both models: the models are whole, the report is not there
    ({"name": "edge.export.json", "nth": 1, "after_bytes": 64}, True,
     ["edge.int8.onnx", "edge.onnx"]),
], ids=["mid-fp32", "mid-int8", "mid-report"])
def test_killed_export_leaves_no_partial_file(rel, reference_run, small_bop, tmp_path, point, int8,
                                              expected):
    ref, _ = reference_run
    out = tmp_path / "models"
    out.mkdir()
    args = ["export", "--checkpoint", str(ref / "best.pt"), "--out", str(out / "edge.onnx"),
            "--dynamic-batch"]
    if int8:
        args += ["--int8", "--calib", str(small_bop), "--calib-samples", "4"]
    marker, log = tmp_path / "marker", tmp_path / "log.txt"
    proc = rel.launch(args, log, point, marker)
    where = rel.wait_marker(proc, marker, log)
    rel.kill(proc)
    assert where["bytes"] == point["after_bytes"], where  # it really died inside the write
    assert _final_files(out) == expected, where
    for name in expected:
        session = PoseSession(out / name)  # a truncated file would not load
        assert [o.name for o in session.metadata.objects] == ["block", "can", "ell"]
        if int8:
            assert session.metadata.calibration_hash  # the second, stamped fp32 write
    assert any(p.name.startswith(".edge") for p in out.iterdir())  # the temporary it was writing


def test_exported_files_get_the_usual_permissions(tmp_path):
    """Atomic writes go through a private temporary file (mode 0600); the model must come out
    readable as any other file the user writes, or a service account cannot load it."""
    import onnx

    from poselectr.checkpoint import save_checkpoint
    from runtime.model_file import write_model

    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    usual = stat.S_IMODE(os.stat(plain).st_mode)
    write_model(onnx.ModelProto(), tmp_path / "m.onnx")
    save_checkpoint(tmp_path / "c.pt", {"x": 1})
    for name in ("m.onnx", "c.pt"):
        assert stat.S_IMODE(os.stat(tmp_path / name).st_mode) == usual, name


def test_export_of_a_bad_checkpoint_is_one_line(tmp_path, capsys, reference_run):
    from poselectr.cli import main

    ref, _ = reference_run
    cut = tmp_path / "cut.pt"
    data = (ref / "best.pt").read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    cases = {
        tmp_path / "missing.pt": "does not exist",
        cut: "truncated",
        tmp_path / "text.pt": "not a readable poselectr checkpoint",
    }
    (tmp_path / "text.pt").write_text(json.dumps({"not": "a checkpoint"}))
    for path, message in cases.items():
        rc = main(["export", "--checkpoint", str(path), "--out", str(tmp_path / "m.onnx")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and err[0].startswith("error: "), (path, err)
        assert message in err[0] and str(path) in err[0]
    assert not (tmp_path / "m.onnx").exists()


def test_export_reduce_range_reaches_the_int8_file(reference_run, small_bop, tmp_path):
    """`export --int8 --reduce-range`: the written file has 7-bit weights and its report says so
    (the flag must reach the quantizer, not only the parser)."""
    import onnx
    from onnx import numpy_helper

    from poselectr.cli import main

    ref, _ = reference_run
    extremes = {}
    for flags in ([], ["--reduce-range"]):
        out = tmp_path / ("rr" if flags else "full") / "edge.onnx"
        out.parent.mkdir()
        assert main(["export", "--checkpoint", str(ref / "best.pt"), "--out", str(out), "--int8",
                     "--calib", str(small_bop), "--calib-samples", "4", *flags]) == 0
        proto = onnx.load(str(out.with_name("edge.int8.onnx")))
        w = [numpy_helper.to_array(t) for t in proto.graph.initializer
             if t.data_type == onnx.TensorProto.INT8 and numpy_helper.to_array(t).size > 1]
        extremes[bool(flags)] = max(int(abs(v.astype(int)).max()) for v in w)
        report = json.loads(out.with_name("edge.export.json").read_text())
        assert report["int8"]["reduce_range"] is bool(flags)
    assert extremes[False] > 64 and extremes[True] <= 64, extremes
