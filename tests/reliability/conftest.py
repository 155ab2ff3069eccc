"""Shared machinery of the reliability suite: poselectr in a subprocess, killed where a test says.

`rel` (a fixture, since importlib mode cannot import a conftest by name) launches
``python -m poselectr.cli ...`` (or `killpoint.py`, which freezes the process at an exact point
of its file output), SIGKILLs it, and checks what it left on disk.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
KILLPOINT = HERE / "killpoint.py"

# Tiny but real: 2 epochs of 4 steps, a checkpoint after every step, validation on 4 crops.
TRAIN = ["train", "--batch-size", "4", "--steps-per-epoch", "4", "--epochs", "2", "--workers", "0",
         "--threads", "1", "--val-limit", "4", "--no-progress", "--checkpoint-every", "1",
         "--patience", "0"]
# metrics.jsonl fields that are measured times, not results: they differ run to run
TIMING_FIELDS = {"crops_per_s", "train_time_s"}


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    env.pop("KILLPOINT", None)
    env.pop("KILLPOINT_MARKER", None)
    env.update(extra or {})
    return env


def launch(args: list[str], log: Path, killpoint: dict | None = None,
           marker: Path | None = None) -> subprocess.Popen:
    """Start `poselectr ARGS` in a subprocess (frozen at `killpoint`, when given)."""
    if killpoint is None:
        cmd, extra = [sys.executable, "-m", "poselectr.cli", *args], {}
    else:
        assert marker is not None
        cmd = [sys.executable, str(KILLPOINT), *args]
        extra = {"KILLPOINT": json.dumps(killpoint), "KILLPOINT_MARKER": str(marker)}
    fh = open(log, "wb")
    try:
        return subprocess.Popen(cmd, cwd=REPO, env=_env(extra), stdout=fh, stderr=subprocess.STDOUT)
    finally:
        fh.close()  # the child holds its own descriptor


def wait_marker(proc: subprocess.Popen, marker: Path, log: Path, timeout: float = 120.0) -> dict:
    """Wait until the frozen process wrote its marker; fail if it ended or took too long."""
    t0 = time.monotonic()
    while not marker.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the process ended (rc {proc.returncode}) before its kill point:\n"
                                 f"{log.read_text()[-3000:]}")
        if time.monotonic() - t0 > timeout:
            kill(proc)
            raise AssertionError(f"no kill point reached within {timeout:g} s:\n{log.read_text()[-3000:]}")
        time.sleep(0.05)
    return json.loads(marker.read_text())


def kill(proc: subprocess.Popen) -> None:
    """SIGKILL: no handler, no finally block, no atexit runs."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


def run(args: list[str], log: Path, timeout: float = 300.0) -> subprocess.CompletedProcess:
    with open(log, "wb") as fh:
        return subprocess.run([sys.executable, "-m", "poselectr.cli", *args], cwd=REPO, env=_env(),
                              stdout=fh, stderr=subprocess.STDOUT, timeout=timeout)


def results(out: Path) -> list[dict]:
    """metrics.jsonl without the timing fields; every line must be whole JSON."""
    path = out / "metrics.jsonl"
    if not path.exists():
        return []
    text = path.read_text()
    assert text == "" or text.endswith("\n"), f"{path} ends in a partial line: {text[-200:]!r}"
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING_FIELDS}
            for line in text.splitlines()]


def check_left_on_disk(out: Path) -> dict | None:
    """What a kill may leave: last.pt/best.pt absent or whole, metrics.jsonl whole lines, nothing
    half-written under a final name. Returns the loaded last.pt (None when absent)."""
    from poselectr.checkpoint import load_checkpoint

    last = None
    if not out.exists():  # killed before the run made its folder (a slow start): nothing to check
        return None
    if (out / "last.pt").exists():
        last = load_checkpoint(out / "last.pt")  # raises on a partial file
    if (out / "best.pt").exists():
        load_checkpoint(out / "best.pt")
    results(out)
    # temporaries (".last.pt.x1y2.tmp", "curves.png.tmp.png") may stay; they are never read
    final = {p.name for p in out.iterdir() if not (p.name.startswith(".") or ".tmp" in p.name)}
    assert final <= {"last.pt", "best.pt", "metrics.jsonl", "curves.png"}, final
    if (out / "curves.png").exists():
        import cv2

        assert cv2.imread(str(out / "curves.png")) is not None, "curves.png is half-written"
    return last


def assert_same_training(out: Path, ref: Path) -> None:
    """The resumed run ended where the uninterrupted one did: metrics and weights, exactly."""
    import torch

    from poselectr.checkpoint import load_checkpoint

    got, want = results(out), results(ref)
    assert [e["epoch"] for e in got] == [e["epoch"] for e in want], (got, want)
    assert got == want
    a, b = load_checkpoint(out / "last.pt"), load_checkpoint(ref / "last.pt")
    assert (a["epoch"], a["step_in_epoch"]) == (b["epoch"], b["step_in_epoch"])
    assert a["model"].keys() == b["model"].keys()
    differ = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not differ, f"{len(differ)} tensors differ from the uninterrupted run, e.g. {differ[:3]}"
    assert [{k: v for k, v in h.items() if k not in TIMING_FIELDS} for h in a["history"]] == want


@pytest.fixture(scope="session")
def reference_run(small_bop, tmp_path_factory):
    """One uninterrupted training run in a subprocess: (out folder, wall seconds)."""
    out = tmp_path_factory.mktemp("reference") / "run"
    log = out.parent / "log.txt"
    t0 = time.monotonic()
    proc = run([*TRAIN, "--data", str(small_bop), "--out", str(out)], log)
    seconds = time.monotonic() - t0
    assert proc.returncode == 0, log.read_text()[-3000:]
    assert len(results(out)) == 2
    return out, seconds


@pytest.fixture(scope="session")
def rel():
    return types.SimpleNamespace(
        TRAIN=TRAIN, launch=launch, wait_marker=wait_marker, kill=kill, run=run, results=results,
        check_left_on_disk=check_left_on_disk, assert_same_training=assert_same_training,
    )
