"""The measurement processes: one per configuration, fed a spec, then timed in bursts.

Both ends of their protocol (JSON lines over a pipe) live here. The parent's end: `Worker`
starts ``python -m bench.workers --serve`` and asks it for bursts of timed runs; `interleave`
gives every live process of a group its bursts in rotating rounds and measures the background
load meanwhile. The child's end: `serve_main` reads the spec, sets it up (`bench.setups`),
answers "ready", then times each "burst" request (`time_calls`) until "exit", when it sends
its peak RSS.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from bench.setups import SETUPS, _status_mb
from bench.stats import background_load, cpu_snapshot

PAUSE_S = 0.05  # between bursts: libgomp's default spin (~300k pauses) and TBB's end well within


class WorkerError(RuntimeError):
    """A measurement process failed to start, answer or finish."""


class Worker:
    """One measurement process (this module with ``--serve``), fed a spec, then timed in bursts.

    Args:
        name: label for tables and logs.
        spec: what to load: {"setup": "torch" | "ort" | "openvino" | "pipeline" | "block-ort" |
            "block-torch" | "gemm", "threads": int, ...}; see `SETUPS`.
        folder: where the process's log goes.
    """

    def __init__(self, name: str, spec: dict, folder: Path) -> None:
        import subprocess

        self.name, self.spec = name, spec
        self.rounds: list[list[float]] = []
        self.info: dict = {}
        self.final: dict = {}
        self.failed: str | None = None
        self.load: dict | None = None  # background CPU while this worker's group was measured
        folder.mkdir(parents=True, exist_ok=True)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
        self.log_path = folder / f"{safe}.log"
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # torch's OpenMP pool (and MKL's) are sized from these at import
        for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[key] = str(spec.get("threads", 1))
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "bench.workers", "--serve"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env, cwd=root,
                text=True, bufsize=1)
        self._send(spec)

    @property
    def count(self) -> int:
        return sum(len(r) for r in self.rounds)

    def _send(self, obj: dict) -> None:
        try:
            self.proc.stdin.write(json.dumps(obj) + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as e:
            raise WorkerError(f"{self.name}: process gone ({e})") from None

    def _recv(self, timeout: float) -> dict:
        import select

        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            raise WorkerError(f"{self.name}: no answer within {timeout:.0f} s")
        line = self.proc.stdout.readline()
        if not line:
            raise WorkerError(f"{self.name}: exited with {self.proc.wait()}: {self.log_tail()}")
        msg = json.loads(line)
        if "error" in msg:
            raise WorkerError(f"{self.name}: {msg['error']}")
        return msg

    def ready(self, timeout: float = 600.0) -> None:
        self.info = self._recv(timeout)

    def burst(self, runs: int, warmup: int, max_seconds: float) -> list[float]:
        self._send({"cmd": "burst", "runs": runs, "warmup": warmup, "max_seconds": max_seconds})
        lat = self._recv(120.0 + 10 * max_seconds)["latencies_ms"]
        self.rounds.append(lat)
        return lat

    def close(self) -> dict:
        if self.proc.poll() is None and not self.failed:
            try:
                self._send({"cmd": "exit"})
                self.final = self._recv(60.0)
            except WorkerError as e:
                self.failed = self.failed or str(e)
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=30)
        except Exception:  # noqa: BLE001 - a hung process is killed, whatever the reason
            self.proc.kill()
            self.proc.wait()
        return self.final

    def log_tail(self, lines: int = 4) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(text[-lines:])[-500:]


def interleave(workers: list[Worker], runs: int, rounds: int, warmup: int, max_seconds: float,
               skipped: list[dict] | None = None) -> list[Worker]:
    """Start-up, `rounds` rotating rounds of bursts, close; returns the workers that succeeded.

    Each worker gets ceil(runs / rounds) runs per round (fewer when its share of `max_seconds`
    runs out, but at least one), `warmup` untimed runs before its first burst and a few before
    each later one (the caches went cold while the others ran).
    """
    import math

    for w in workers:
        try:
            w.ready()
        except WorkerError as e:
            w.failed = str(e)
    per = max(1, math.ceil(runs / rounds))
    live = [w for w in workers if not w.failed]
    before = cpu_snapshot([w.proc.pid for w in live])
    for r in range(rounds):
        if not live:
            break
        k = r % len(live)
        for w in live[k:] + live[:k]:
            if w.failed or w.count >= runs:
                continue
            try:
                w.burst(min(per, runs - w.count), warmup if r == 0 else min(warmup, 3),
                        max_seconds / rounds)
            except WorkerError as e:
                w.failed = str(e)
            time.sleep(PAUSE_S)
    load = background_load(before, cpu_snapshot([w.proc.pid for w in live]))
    for w in workers:
        w.load = load
        w.close()
        if w.failed and skipped is not None:
            skipped.append({"what": w.name, "reason": w.failed, "log": str(w.log_path)})
    return [w for w in workers if not w.failed and w.rounds]


def time_calls(fn, runs: int, warmup: int, max_seconds: float, min_runs: int = 1,
               warm_fn=None) -> list[float]:
    """Latencies [ms] of `fn()` after up to `warmup` untimed calls (of `warm_fn` if given, and
    for at most about `max_seconds`); stops early once `max_seconds` have passed and `min_runs`
    are done."""
    import gc

    warm_end = time.perf_counter() + max(0.5, max_seconds)
    for _ in range(warmup):
        (warm_fn or fn)()
        if time.perf_counter() > warm_end:
            break
    gc.collect()
    gc.disable()  # a collection inside a timed run is noise, not the backend
    try:
        times = []
        deadline = time.perf_counter() + max_seconds
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            t1 = time.perf_counter()
            times.append((t1 - t0) * 1e3)
            if t1 > deadline and len(times) >= min_runs:
                break
    finally:
        gc.enable()
    return times


def serve_main() -> int:
    """The measurement process: a spec on stdin, then 'burst' requests; answers on stdout."""
    import traceback

    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # whatever a library prints goes to the log, not into the protocol

    def say(obj: dict) -> None:
        proto.write(json.dumps(obj) + "\n")
        proto.flush()

    spec = json.loads(sys.stdin.readline())
    try:
        fn, info, extra = SETUPS[spec["setup"]](spec)
    except Exception as e:  # noqa: BLE001 - reported to the parent, which skips this backend
        traceback.print_exc()
        say({"error": f"{type(e).__name__}: {str(e).strip().splitlines()[0][:300] if str(e).strip() else ''}"})
        return 1
    final, warm = extra if extra else (None, None)
    info["rss_after_load_mb"] = _status_mb("VmRSS")
    say({"ready": True, **info})
    for line in sys.stdin:
        cmd = json.loads(line)
        if cmd["cmd"] == "burst":
            try:
                lat = time_calls(fn, cmd["runs"], cmd["warmup"], cmd["max_seconds"], warm_fn=warm)
            except Exception as e:  # noqa: BLE001
                traceback.print_exc()
                say({"error": f"{type(e).__name__}: {e}"})
                return 1
            say({"latencies_ms": lat})
        elif cmd["cmd"] == "exit":
            say({"rss_peak_mb": _status_mb("VmHWM"), **(final() if final else {})})
            return 0
    return 0


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        sys.exit(serve_main())
    print("this module's own entry point is for its measurement processes; run `poselectr bench`",
          file=sys.stderr)
    sys.exit(2)
