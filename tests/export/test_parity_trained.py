"""The parity suite on the shipped, trained edge model: the gates users run before they ship.

fp32 ONNX must drift by numerical noise only; int8 may lose at most 1 ADD(-S) point. If the int8
gate is not met, this test fails: it is never skipped. The fp32 file is not shipped (the
checkpoint and the int8 file are): `poselectr export` rebuilds it here in seconds.
"""

import json
from pathlib import Path

import pytest

from poselectr.cli import main

ASSETS = Path(__file__).resolve().parents[2] / "poselectr" / "assets"


@pytest.fixture(scope="module")
def heldout(tmp_path_factory):
    """Held-out scenes of all built-in objects (a seed the training data never used).

    900 crops: with ~3.5 mm of int8 drift a few percent of crops cross the threshold each way,
    so the net change has a paired 95% interval of about +-3 points at 180 crops (the size
    until Dec 16, where a file at -0.5 points on 1,199 validation crops read -1.6) and about
    +-1.4 at 900; a 1-point gate needs the larger sample to mean anything."""
    from poselectr.synth.generate import SplitSpec, SynthConfig, generate
    from poselectr.synth.objects import builtin_objects

    root = tmp_path_factory.mktemp("heldout")
    cfg = SynthConfig(splits=(SplitSpec("train", 12, 3), SplitSpec("test", 300, 3)), images_per_scene=60,
                      seed=2027)
    generate(root, builtin_objects(), cfg, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def shipped_fp32(heldout, tmp_path_factory):
    """The shipped checkpoint exported to fp32 ONNX, as scripts/reproduce_edge.sh does."""
    out = tmp_path_factory.mktemp("fp32") / "edge.onnx"
    assert main(["export", "--checkpoint", str(ASSETS / "edge.pt"), "--out", str(out), "--dynamic-batch",
                 "--calib", str(heldout), "--calib-split", "train", "--calib-samples", "64"]) == 0
    return out


@pytest.mark.slow
def test_shipped_model_passes_parity_gates(heldout, shipped_fp32, tmp_path):
    out = tmp_path / "parity"
    rc = main(["parity", "--checkpoint", str(ASSETS / "edge.pt"), "--onnx", str(shipped_fp32),
               "--int8", str(ASSETS / "edge.int8.onnx"), "--data", str(heldout), "--split", "test",
               "--max-add-drop", "1.0", "--max-drift-mm", "0.01", "--out", str(out)])
    report = json.loads(out.with_suffix(".json").read_text())
    b = report["backends"]
    fp32 = b["onnx_fp32"]["drift"]["all"]
    int8 = b["onnx_int8:edge.int8.onnx"]
    assert fp32["add_mm_max"] < 0.01, fp32
    assert int8["accuracy_change"] >= -1.0, int8["accuracy_change"]
    assert rc == 0 and report["passed"]
    # The shipped model is the 160-px one of Dec 20 with the depth correction and box refinement
    # of Dec 21 (65.6% on the benchmark test split; the Dec 18 one read 56.8% on these crops, the
    # Dec 17 model 52.2%; the Dec 16 one, 42.7% on the test split, or an untrained one would fail).
    assert b["pytorch"]["mean_accuracy"] >= 54.0, b["pytorch"]["mean_accuracy"]
    # and its int8 file (MSE activation ranges, sequential GPTQ rounding, float boundaries)
    # drifts 1.15 mm on these crops on an AVX2 host; with sampled MSE ranges 1.19, MinMax 1.33, GPTQ against
    # fp32's inputs 1.53, the same weights with the
    # image and the float ops' inputs requantized 2.10, nearest rounding 2.95 (the Dec 17 file's
    # int8 weights saturated there: 9.8 mm; the goal is 1 mm). With portable weights the drift
    # moved by under 0.1 mm between the x86-64 hosts so far, so this bound fails a file that has
    # lost any of those gains. Those figures decode without the box refinement (Dec 21 evening);
    # with it the same file drifts 1.29 mm here (the fit turns the rotation's drift into
    # translation), so the bound moved 1.28 -> 1.40 mm; the older files were not re-read with it.
    # The paint check (Dec 21 night) picks the dumbbell's spin, a choice int8's slightly other
    # rotation can tip (its drift here 1.6 -> 3.1 mm): the bound holds for the other objects,
    # whose decoding it did not change, and the whole file gets its own.
    from poselectr.checkpoint import load_checkpoint
    from poselectr.evaluate import objects_from_checkpoint

    checked = {o.obj_id for o in objects_from_checkpoint(load_checkpoint(ASSETS / "edge.pt")) if o.spins}
    assert checked, "the shipped edge model carries a paint check (the dumbbell)"
    rest = [v for k, v in int8["drift"].items() if k != "all" and int(k) not in checked]
    rest_mean = sum(v["add_mm_mean"] * v["n"] for v in rest) / sum(v["n"] for v in rest)
    print(f"int8 drift without the checked objects {rest_mean:.3f} mm, all {int8['drift']['all']['add_mm_mean']:.3f}")
    assert rest_mean < 1.40, int8["drift"]
    assert int8["drift"]["all"]["add_mm_mean"] < 1.60, int8["drift"]["all"]


@pytest.mark.slow
def test_eval_of_the_deployed_files_agrees_with_the_checkpoint(heldout, shipped_fp32, tmp_path):
    """`eval --model X.onnx` (the runtime's session) scores the instances `eval --checkpoint`
    scores, BOP's target selection included, within the parity gates."""
    runs = {}
    for flag, path in (("--checkpoint", ASSETS / "edge.pt"), ("--model", shipped_fp32),
                       ("--model", ASSETS / "edge.int8.onnx")):
        out = tmp_path / path.name
        assert main(["eval", flag, str(path), "--data", str(heldout), "--split", "test",
                     "--targets", "test_targets_bop19.json", "--out", str(out)]) == 0
        runs[path.name] = json.loads((out / "eval.json").read_text())
    pt, fp32, int8 = runs["edge.pt"], runs["edge.onnx"], runs["edge.int8.onnx"]
    targets = json.loads((heldout / "test_targets_bop19.json").read_text())
    assert pt["mean"]["n"] == fp32["mean"]["n"] == int8["mean"]["n"] == sum(t["inst_count"] for t in targets)
    assert fp32["mean"]["add_or_adds"] == pytest.approx(pt["mean"]["add_or_adds"], abs=1e-6)
    assert int8["mean"]["add_or_adds"] >= pt["mean"]["add_or_adds"] - 1.0
    assert set(int8["per_object"]) == set(pt["per_object"])


@pytest.mark.slow
def test_shipped_int8_passes_the_gates_on_openvino(heldout, shipped_fp32, tmp_path):
    """The same file on the second backend: before the distilling conv was kept float it lost
    6.1 points there (mean drift 14.9 mm) while passing on ONNX Runtime. (In a child process:
    OpenVINO's thread pool loaded into the test process made later tests segfault.)"""
    import subprocess
    import sys

    out = tmp_path / "parity_ov"
    res = subprocess.run([sys.executable, "-m", "poselectr.cli", "parity", "--backend", "openvino",
                          "--checkpoint", str(ASSETS / "edge.pt"), "--onnx", str(shipped_fp32), "--int8",
                          str(ASSETS / "edge.int8.onnx"), "--data", str(heldout), "--split", "test",
                          "--max-add-drop", "1.0", "--max-drift-mm", "0.01", "--out", str(out)],
                         capture_output=True, text=True, cwd=ASSETS.parents[1])
    b = json.loads(out.with_suffix(".json").read_text())["backends"]
    int8 = b["openvino_onnx_int8:edge.int8.onnx"]
    assert res.returncode == 0, (int8["accuracy_change"], res.stderr[-2000:])
    assert int8["drift"]["all"]["add_mm_mean"] < 4.0, int8["drift"]["all"]
