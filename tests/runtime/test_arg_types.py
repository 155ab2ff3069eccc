"""Bad numbers on the command line are usage errors that name the flag, before any work starts."""

from __future__ import annotations

import argparse

import pytest

from poselectr.cli import main
from runtime.arg_types import non_negative_int, positive_int, positive_seconds


@pytest.mark.parametrize("kind, good, bad", [
    (positive_int, {"1": 1, "64": 64}, ["0", "-3", "2.5", "many"]),
    (non_negative_int, {"0": 0, "7": 7}, ["-1", "x"]),
    (positive_seconds, {"0.5": 0.5, "30": 30.0}, ["0", "-1", "inf", "nan", "soon"]),
])
def test_types_keep_the_good_values_and_refuse_the_bad(kind, good, bad):
    for text, value in good.items():
        assert kind(text) == value
    for text in bad:
        with pytest.raises(argparse.ArgumentTypeError):
            kind(text)


@pytest.mark.parametrize("argv, flag", [
    (["eval", "--checkpoint", "x.pt", "--data", "d", "--limit", "-1"], "--limit"),
    (["eval", "--checkpoint", "x.pt", "--data", "d", "--batch-size", "0"], "--batch-size"),
    (["parity", "--checkpoint", "x.pt", "--data", "d", "--threads", "-2"], "--threads"),
    (["run", "--model", "m.onnx", "--source", "0", "--read-timeout", "inf"], "--read-timeout"),
    (["run", "--model", "m.onnx", "--source", "0", "--test-time-crops", "3"], "--test-time-crops"),
    (["eval", "--checkpoint", "x.pt", "--data", "d", "--test-time-crops", "0"], "--test-time-crops"),
])
def test_bad_numbers_are_refused_when_parsed(argv, flag, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and "Traceback" not in err


@pytest.mark.parametrize("out", [".", "folder"])
def test_parity_out_must_be_a_file_prefix_not_a_folder(out, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder").mkdir()
    assert main(["parity", "--checkpoint", "x.pt", "--data", "d", "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --out {out} is a folder; it takes a file prefix")


def test_emulated_target_parity_refuses_test_time_crops(tmp_path, capsys):
    assert main(["parity", "--target", "aarch64", "--int8", "m.onnx", "--data", "d", "--test-time-crops", "5",
                 "--out", str(tmp_path / "p")]) == 2
    assert "--test-time-crops is for host parity" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["eval", "--model", "m.onnx", "--data", "d", "--precision", "bf16"], "--precision bf16 is OpenVINO's"),
    (["eval", "--checkpoint", "x.pt", "--data", "d", "--backend", "openvino", "--precision", "bf16"],
     "--precision bf16 is for an exported model on OpenVINO"),
    (["parity", "--checkpoint", "x.pt", "--onnx", "m.onnx", "--data", "d", "--precision", "bf16"],
     "--precision bf16 is OpenVINO's"),
    (["parity", "--target", "aarch64", "--int8", "m.onnx", "--data", "d", "--backend", "openvino",
      "--precision", "bf16"], "--precision is for host parity on OpenVINO"),
])
def test_bf16_where_it_cannot_run_is_refused_before_anything_loads(argv, message, tmp_path, capsys):
    """None of these files exists: the refusal comes first, not a missing-file error minutes in,
    and never a quiet fp32 run labelled bf16."""
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err


def test_a_missing_optional_dependency_names_its_extra(monkeypatch, capsys):
    monkeypatch.setitem(__import__("sys").modules, "rerun", None)  # import rerun -> ModuleNotFoundError
    assert main(["demo", "--frames", "1", "--objects", "1"]) == 2
    assert capsys.readouterr().err.strip().endswith(
        "needs rerun, which is not installed: pip install 'poselectr[viz]'")
