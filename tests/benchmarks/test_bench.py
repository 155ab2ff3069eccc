"""`poselectr bench` end to end on a tiny random-weight model: every JSON field, no timing asserts.

The machine is shared and noisy, so nothing here checks a latency; it checks that every
measurement ran, in its own process, and that the report is complete and consistent.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from poselectr.checkpoint import save_checkpoint
from poselectr.cli import main
from poselectr.config import make_config
from poselectr.models import build_model

TINY = dict(input_size=64, dim=32, heads=2, head_hidden=32, num_objects=2)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    cfg = make_config("edge", **TINY)
    torch.manual_seed(0)
    model = build_model(cfg.model)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    objects = [dict(obj_id=i + 1, name=f"obj{i + 1}", diameter=0.1, symmetric=i == 1,
                    bbox_min=(-0.05,) * 3, bbox_size=(0.1,) * 3) for i in range(2)]
    save_checkpoint(path, {"config": cfg.to_dict(), "model": model.state_dict(), "objects": objects})
    return path


@pytest.fixture(scope="module")
def report(tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    rc = main(["bench", "--checkpoint", str(tiny_checkpoint), "--out", str(out),
               "--backends", "torch-fp32,ort-fp32,ort-int8", "--threads", "1", "--batch", "1,2",
               "--runs", "4", "--rounds", "2", "--warmup", "1", "--max-seconds", "0.5",
               "--e2e-frames", "3", "--sizes", "64", "--orders", "3", "--nodes", "4",
               "--scaling-runs", "2", "--calib-count", "4"])
    assert rc == 0
    rep = json.loads((out / "bench.json").read_text())
    return rep, out


def _finite(x):
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_report_has_every_section(report):
    rep, out = report
    for key in ("schema", "created", "machine", "model", "settings", "backends", "accuracy", "probe",
                "efficiency", "e2e", "scaling", "skipped", "contention", "targets", "seconds",
                "markdown"):
        assert key in rep, key
    assert rep["schema"] == "poselectr-bench-1"
    assert rep["skipped"] == [], rep["skipped"]
    assert (out / "bench.md").read_text() == rep["markdown"]
    assert (out / "model.onnx").is_file() and (out / "model.int8.onnx").is_file()
    assert rep["accuracy"] is None  # no --data


def test_backend_rows(report):
    rep, _ = report
    rows = {(r["backend"], r["threads"], r["batch"]): r for r in rep["backends"]}
    assert set(rows) == {(b, 1, n) for b in ("torch-fp32", "ort-fp32", "ort-int8") for n in (1, 2)}
    for r in rows.values():
        lat = r["latency_ms"]
        assert lat["runs"] == r["runs"] >= 2
        assert lat["min"] <= lat["p50"] <= lat["p90"] <= lat["p99"]
        assert len(lat["round_medians"]) == 2
        for key in ("throughput_ips", "file_bytes", "rss_peak_mb", "rss_after_import_mb",
                    "rss_model_mb", "ratio_vs_torch", "ratio_vs_ort_fp32", "speedup_vs_torch", "load_s"):
            assert _finite(r[key]), (key, r[key])
        assert r["rss_peak_mb"] >= r["rss_after_import_mb"] > 0
        assert "accuracy_add_s_0.1d" in r
    assert rows[("torch-fp32", 1, 1)]["ratio_vs_torch"] == pytest.approx(1.0)
    for r in rows.values():  # the ratio is this backend's time over torch's, paired per round
        torch_row = rows[("torch-fp32", r["threads"], r["batch"])]
        rounds = [x / y for x, y in zip(r["latency_ms"]["round_medians"], torch_row["latency_ms"]["round_medians"])]
        assert r["ratio_vs_torch"] == pytest.approx(float(np.median(rounds)))
    assert rows[("ort-fp32", 1, 1)]["ratio_vs_ort_fp32"] == pytest.approx(1.0)
    # the runtime backends never import torch: their processes stay far below torch's RSS
    assert rows[("ort-int8", 1, 1)]["rss_after_import_mb"] < rows[("torch-fp32", 1, 1)]["rss_after_import_mb"]
    assert rows[("ort-int8", 1, 1)]["file_bytes"] < rows[("ort-fp32", 1, 1)]["file_bytes"]


def test_model_and_macs(report):
    rep, _ = report
    m = rep["model"]
    assert m["preset"] == "edge" and m["config"]["input_size"] == 64 and m["objects"] == 2
    macs = m["macs_onnx"]
    assert 0 < macs["int8_executed"] <= macs["int8_qdq"] <= macs["total"]
    # the ONNX count and torch's FLOP counter agree to a few percent (norms/activations aside)
    assert macs["total"] == pytest.approx(m["macs"], rel=0.05)
    assert any("/head/" in n for n in macs["float_nodes"])  # the pose head stays float
    assert 0 < m["file_ratio_int8_vs_fp32"] < 1
    assert "random" in m["calibration"]


def test_efficiency_probe_and_targets(report):
    rep, _ = report
    eff = rep["efficiency"]["rows"]
    assert {(e["backend"], e["batch"]) for e in eff} == {("ort-int8", 1), ("ort-int8", 2)}
    for e in eff:
        assert _finite(e["achieved_gops"]) and e["achieved_gops"] > 0
        peaks = e["peaks"]
        assert peaks["cores"] == 1
        assert "clock_source" in peaks and "vnni" in peaks and "amx" in peaks
        if peaks["vnni"]:
            assert _finite(e["fraction_vnni_peak"]) and peaks["vnni"]["source"]
    probe = rep["probe"]
    assert "compiled" in probe and "ort_int8_gemm" in probe
    assert _finite(probe["ort_int8_gemm"]["1"]["gmacs"])
    names = [t["target"] for t in rep["targets"]]
    assert len(names) == 5
    for t in rep["targets"]:
        assert set(t) >= {"value", "goal", "met", "threads", "batch"}
        assert t["threads"] == 1  # only one thread count measured
        better, goal = t["goal"].split()
        expect = t["value"] <= float(goal) if better == "<=" else t["value"] >= float(goal)
        assert t["met"] is expect, t  # met says what the value and the goal say


def test_targets_count_every_int8_backend_measured():
    """The targets are for the best backend, so OpenVINO int8 gets its own rows when measured
    (and none when it is not), each row judged by its own value."""
    from bench.report import TARGETS, targets

    def row(backend, p50, vs_torch, vs_ort):
        return {"backend": backend, "batch": 1, "threads": 2, "ratio_vs_torch": vs_torch,
                "ratio_vs_ort_fp32": vs_ort, "latency_ms": {"p50": p50, "p10": p50 * 0.9}}

    def e2e(backend, fps):
        return {"backend": backend, "threads": 2, "undistort": True, "tracked": True, "fps": fps,
                "frame_ms": {"p10": 900 / fps}}

    rows = [row("torch-fp32", 10.0, 1.0, 3.0), row("ort-fp32", 3.0, 0.3, 1.0), row("ort-int8", 2.5, 0.25, 0.8)]
    rep = {"backends": rows, "e2e": [e2e("ort-int8", 300.0)], "efficiency": {"rows": []},
           "model": {"file_ratio_int8_vs_fp32": 0.36}}
    assert not any("openvino" in t["target"] for t in targets(rep))
    rep["backends"] = rows + [row("openvino-int8", 1.8, 0.18, 0.6)]
    rep["e2e"] = [e2e("ort-int8", 300.0), e2e("openvino-int8", 450.0)]
    got = {t["target"]: t for t in targets(rep)}
    assert got["openvino-int8 / torch-fp32 latency (paired p50)"]["met"] is True
    assert got["ort-int8 / torch-fp32 latency (paired p50)"]["met"] is False
    fps = got["end-to-end FPS (openvino-int8, undistortion, tracking, 1 object)"]
    assert fps["value"] == 450.0 and fps["met"] is (450.0 >= TARGETS["e2e_fps"])
    assert got["end-to-end FPS (ort-int8, undistortion, tracking, 1 object)"]["value"] == 300.0
    assert not any("bf16" in name for name in got)
    # the frame-rate goal is for the best backend, int8 or not: OpenVINO bf16's loop counts too
    rep["e2e"].append(e2e("openvino-bf16", 520.0))
    got = {t["target"]: t for t in targets(rep)}
    bf16 = got["end-to-end FPS (openvino-bf16, undistortion, tracking, 1 object)"]
    assert bf16["value"] == 520.0 and bf16["met"] is (520.0 >= TARGETS["e2e_fps"])
    assert bf16["value_at_p10"] == pytest.approx(1e3 / (900 / 520.0))


def test_paired_ratio_is_a_over_b_per_round():
    from bench.stats import paired_ratio

    a = {"round_medians": [2.0, 4.0, 3.0]}
    b = {"round_medians": [1.0, 1.0, 2.0]}
    assert paired_ratio(a, b) == pytest.approx(2.0)  # median of 2, 4, 1.5
    assert paired_ratio(b, a) == pytest.approx(0.5)
    assert paired_ratio(a, {"round_medians": []}) is None


def test_end_to_end(report):
    rep, _ = report
    e2e = {(e["backend"], e["threads"], e["undistort"], e["tracked"]): e for e in rep["e2e"]}
    assert set(e2e) == {("ort-int8", 1, True, False), ("ort-fp32", 1, True, False),
                        ("ort-int8", 1, False, False), ("ort-int8", 1, True, True)}
    assert e2e[("ort-int8", 1, True, True)]["frame"].endswith(", tracked")
    target = next(t for t in rep["targets"] if t["target"].startswith("end-to-end FPS"))
    assert "tracking" in target["target"] and target["value"] == e2e[("ort-int8", 1, True, True)]["fps"]
    for e in e2e.values():
        assert e["frames"] == 3 and _finite(e["fps"]) and e["fps"] > 0
        stages = e["stage_ms"]
        assert set(stages) == {"capture", "preprocess", "inference", "postprocess"}
        assert stages["capture"] == 0.0 and stages["inference"] > 0
        assert "640x480" in e["frame"]


def test_end_to_end_on_openvino(report):
    """The runtime pipeline, tracked, on OpenVINO (`poselectr run --backend openvino`): the row
    bench adds when it measures openvino-int8."""
    pytest.importorskip("openvino")  # the openvino extra; .ci/run installs it
    from bench.setups import SETUPS

    _, out = report
    spec = {"setup": "pipeline", "path": str(out / "model.int8.onnx"), "threads": 1, "undistort": True,
            "track": True, "backend": "openvino-int8", "runtime": "openvino"}
    fn, info, (final, warm) = SETUPS["pipeline"](spec)
    warm()
    for _ in range(3):
        fn()
    stages = final()["stage_ms"]
    assert info["frame"].endswith(", tracked") and stages["inference"] > 0 and stages["preprocess"] > 0
    assert info["session"] == "OpenVinoSession"


def test_scaling(report):
    rep, _ = report
    sc = rep["scaling"]
    for key in ("input_size", "order"):
        (row,) = sc[key]
        for field in ("macs", "graph_block_macs", "graph_block_mac_share", "torch-fp32", "ort-fp32",
                      "ort-int8", "int8_vs_torch", "int8_vs_ort_fp32"):
            assert _finite(row[field]), (key, field)
    nodes = sc["nodes"]
    (row,) = nodes["rows"]
    assert row["graph_nodes"] == 4 and row["grid"] == 2
    assert nodes["preset_nodes"] == 4  # 64 px / 16 = 4x4 tokens, distilled to 2x2
    for field in ("propagation_macs", "projection_macs", "torch-fp32", "ort-fp32", "share_ort-fp32",
                  "share_macs"):
        assert _finite(row[field]), field


def test_bad_arguments_are_named(tiny_checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--checkpoint", str(tiny_checkpoint), "--backends", "tensorrt"])
    assert "unknown backend" in capsys.readouterr().err
    rc = main(["bench", "--checkpoint", str(tiny_checkpoint), "--preset", "paper",
               "--out", str(tmp_path)])
    assert rc == 2
    assert "preset" in capsys.readouterr().err


def test_accuracy_is_scored_per_backend_through_the_dataset_hook(tiny_checkpoint, tmp_path, monkeypatch):
    """--data goes through held_out_batches (bench/inputs.py, the dataset module's one entry point,
    called by bench.runner); here it is replaced by a generated held-out set whose ground truth
    is the pose the untrained network's output bias decodes to, for half the crops, and a pose
    0.5 m away for the rest."""
    import numpy as np

    from bench import runner
    from bench.inputs import random_crops
    from runtime.geometry import decode_pose
    from runtime.metadata import ModelMetadata, ObjectInfo

    S, n = TINY["input_size"], 8
    meta = ModelMetadata(input_size=S, objects=(ObjectInfo(1, "o", 0.1, False, (-0.05,) * 3, (0.1,) * 3),))
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    box = np.tile([320.0, 240.0, 100.0], (n, 1))
    code = np.tile([1.0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 1.0], (n, 1))
    R, t = decode_pose(code, K, box, "site")
    t[n // 2:, 2] += 0.5
    batch = {"image": random_crops(meta, n, seed=5), "obj_index": np.zeros(n, np.int64),
             "obj_id": np.ones(n, np.int64), "K": np.tile(K, (n, 1, 1)), "box": box, "R": R, "t": t,
             "scene_id": np.zeros(n, np.int64), "im_id": np.arange(n)}
    points = {1: np.random.default_rng(0).uniform(-0.05, 0.05, (200, 3)),
              2: np.random.default_rng(1).uniform(-0.05, 0.05, (200, 3))}
    calls = []

    def fake_set(data, cfg, meta_, split="test", limit=None, batch_size=64):
        calls.append((data, split, limit))
        return (lambda: iter([batch])), points

    monkeypatch.setattr(runner, "held_out_batches", fake_set)
    rc = main(["bench", "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path), "--data", "DATA",
               "--data-limit", "8", "--backends", "torch-fp32,ort-fp32,ort-int8", "--threads", "1",
               "--batch", "1", "--runs", "2", "--rounds", "1", "--warmup", "1", "--max-seconds", "0.3",
               "--e2e-frames", "0", "--no-scaling", "--no-probe", "--calib-count", "4"])
    assert rc == 0
    rep = json.loads((tmp_path / "bench.json").read_text())
    assert ("DATA", "train", 4) in calls and ("DATA", "test", 8) in calls  # calibrate, then score
    assert "DATA/train" in rep["model"]["calibration"]
    acc = rep["accuracy"]
    assert set(acc) == {"torch-fp32", "ort-fp32", "ort-int8"}
    for name, a in acc.items():
        assert a["n"] == n and a["mean_add_or_adds"] == pytest.approx(50.0), name
        assert a["change_vs_torch"] == pytest.approx(0.0)
    for r in rep["backends"]:
        assert r["accuracy_add_s_0.1d"] == pytest.approx(50.0)


@pytest.mark.parametrize(("flags", "macs_per_cycle"), [
    (["avx2", "avx512f", "avx512bw", "avx512_vnni"], 128),
    (["avx2", "avx_vnni"], 64),
    (["avx2", "avx512f", "avx512bw"], 64),  # Skylake-SP: the int16 two-step on zmm, twice AVX2's
    (["avx2"], 32),
])
def test_int8_peak_follows_the_widest_int8_instruction(flags, macs_per_cycle):
    from bench.machine import int8_peaks

    machine = {"cpu": {"flags": flags, "cpuinfo_mhz": 2000.0}}
    peak = int8_peaks(machine, {}, cores=2)["vnni"]
    assert peak["macs_per_cycle_per_core"] == macs_per_cycle
    assert peak["gops"] == pytest.approx(2 * macs_per_cycle * 2 * 2.0)


def test_int8_peak_is_never_below_the_measured_rate():
    """A CPU that runs VNNI faster than the ISA table assumes (AMD Zen 5: 191-193 MACs/cycle/core
    measured) would otherwise report fractions of a 'peak' it exceeds."""
    from bench.machine import int8_peaks

    machine = {"cpu": {"flags": ["avx2", "avx512f", "avx512bw", "avx512_vnni"]}}
    probe = {"compiled": {"instruction": "vpdpbusd zmm", "by_copies": {"2": {
        "clock_ghz": 3.0, "vnni_gmacs_total": 1200.0, "vnni_macs_per_cycle_per_core": 200.0}}}}
    peaks = int8_peaks(machine, probe, cores=2)
    assert peaks["vnni"]["gmacs"] == 1200.0 and peaks["vnni"]["macs_per_cycle_per_core"] == pytest.approx(200.0)
    assert "measured" in peaks["vnni"]["source"]
    probe["compiled"]["by_copies"]["2"]["vnni_gmacs_total"] = 500.0  # under the table's 768: the table's
    assert int8_peaks(machine, probe, cores=2)["vnni"]["gmacs"] == pytest.approx(128 * 2 * 3.0)


def test_bench_runs_a_crop_geometry_model_on_every_backend(tmp_path):
    """A model that reads the crop geometry is timed, calibrated and run end to end with it
    (its third input fed on every backend; the pipeline's from the box)."""
    cfg = make_config("edge", **TINY, crop_geometry=True)
    torch.manual_seed(0)
    model = build_model(cfg.model)
    path = tmp_path / "geo.pt"
    objects = [dict(obj_id=i + 1, name=f"obj{i + 1}", diameter=0.1, symmetric=False,
                    bbox_min=(-0.05,) * 3, bbox_size=(0.1,) * 3) for i in range(2)]
    save_checkpoint(path, {"config": cfg.to_dict(), "model": model.state_dict(), "objects": objects})
    backends = "torch-fp32,ort-fp32,ort-int8" + (",openvino-int8" if _has_openvino() else "")
    rc = main(["bench", "--checkpoint", str(path), "--out", str(tmp_path / "b"), "--backends", backends,
               "--threads", "1", "--batch", "1", "--runs", "3", "--rounds", "2", "--warmup", "1",
               "--max-seconds", "0.5", "--e2e-frames", "3", "--no-scaling", "--no-probe", "--calib-count", "4"])
    assert rc == 0
    rep = json.loads((tmp_path / "b" / "bench.json").read_text())
    assert rep["skipped"] == [], rep["skipped"]
    assert {r["backend"] for r in rep["backends"]} == set(backends.split(","))
    assert all(_finite(r["latency_ms"]["p50"]) for r in rep["backends"])
    assert rep["e2e"] and all(_finite(e["fps"]) and e["fps"] > 0 for e in rep["e2e"])


def _has_openvino() -> bool:
    import importlib.util

    return importlib.util.find_spec("openvino") is not None
