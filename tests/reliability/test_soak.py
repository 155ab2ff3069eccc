"""The soak benchmark: a short run through the real path (renderer, runtime, Rerun recording) stays
within the memory bound, and the gate that judges RSS samples catches growth."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SOAK = Path(__file__).resolve().parents[2] / "benchmarks" / "soak.py"


@pytest.fixture(scope="module")
def soak():
    spec = importlib.util.spec_from_file_location("soak", SOAK)
    module = importlib.util.module_from_spec(spec)
    sys.modules["soak"] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("soak", None)


def test_short_soak_stays_within_the_memory_bound(tmp_path):
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, str(SOAK), "--frames", "300", "--warmup", "100",
                           "--sample-every", "50", "--json", str(out), "-q"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    d = json.loads(out.read_text())
    v = d["verdict"]
    assert v["ok"] and v["frames"] == 300 and v["growth_mb"] <= 50.0
    assert d["frames"] == 300 and d["crops"] >= 300  # the three objects are boxed most frames
    assert d["rrd_mb"] > 0.5  # the recording was written as it went
    assert [n for n, _ in d["samples"]] == [50, 100, 150, 200, 250, 300]
    assert "| verdict" in proc.stdout and "PASS" in proc.stdout


def test_the_gate_passes_flat_memory_and_catches_growth(soak):
    rng = np.random.default_rng(0)
    frames = np.arange(100, 10_001, 100)
    # warm-up allocations, then flat with noise: passes
    flat = [(0 + 50, 700.0)] + [(int(n), 740.0 + rng.normal(0, 1.0)) for n in frames]
    v = soak.analyse(flat, warmup=500, bound_mb=50, rss_start=690.0)
    assert v.ok and abs(v.slope_mb_per_1000) < 0.5 and v.rss_warm_mb > 735
    # 8 KB a frame: +79 MB over 9,500 frames after warm-up, 8.2 MB per 1000 frames
    leak = [(int(n), 740.0 + 0.0082 * n) for n in frames]
    v = soak.analyse(leak, warmup=500, bound_mb=50, rss_start=690.0)
    assert not v.ok and v.growth_mb == pytest.approx(0.0082 * 9500)
    assert v.slope_mb_per_1000 == pytest.approx(8.2)
    # a spike inside the warm-up is not growth
    spike = [(100, 900.0), (200, 740.0)] + [(int(n), 741.0) for n in frames[2:]]
    assert soak.analyse(spike, warmup=200, bound_mb=50, rss_start=690.0).ok


def test_a_failing_verdict_is_the_exit_code(soak, monkeypatch, capsys):
    samples = [(100, 700.0), (200, 800.0), (300, 900.0)]
    bad = soak.analyse(samples, warmup=100, bound_mb=50, rss_start=690.0)
    info = {"seconds": 1.0, "fps_wall": 300.0, "render_ms": 1.0, "rerun_ms": 1.0,
            "preprocess_ms": 1.0, "inference_ms": 1.0, "postprocess_ms": 1.0, "rrd_mb": 1.0,
            "no_rerun": False, "jpeg_quality": 75, "max_fps": 10.0, "crops": 3, "invalid_poses": 0}
    monkeypatch.setattr(soak, "soak", lambda args: (bad, info))
    assert soak.main(["--frames", "300"]) == 1
    assert "FAIL: memory grows" in capsys.readouterr().out
    assert soak.main(["--frames", "0"]) == 2


def test_saving_batches_chunks_for_seconds(tmp_path, monkeypatch):
    """The process saving a recording grew with every chunk the SDK cut (one per entity per
    0.2 s tick, rerun's default): saving batches for 2 s unless told otherwise."""
    import rerun as rr

    from viz import rerun_log

    seen = []
    real = rr.RecordingStream

    def spy(*args, **kwargs):
        seen.append(kwargs.get("batcher_config"))
        return real(*args, **kwargs)

    monkeypatch.setattr(rr, "RecordingStream", spy)
    rerun_log.RerunLogger(f"save:{tmp_path / 'a.rrd'}").close()
    rerun_log.RerunLogger(f"save:{tmp_path / 'b.rrd'}", flush_tick_s=0.5).close()
    assert [c.flush_tick.total_seconds() for c in seen] == [rerun_log.SAVE_FLUSH_TICK_S, 0.5]
    assert rerun_log.SAVE_FLUSH_TICK_S >= 1.0
