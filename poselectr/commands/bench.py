"""`poselectr bench`: latency, throughput, size, memory, accuracy and efficiency per backend.

Everything is measured in one run on the machine it runs on, and comparisons are ratios
against PyTorch eager fp32 from that same run: the machines this project runs on are shared and
noisy, so absolute numbers from different runs are not comparable; ratios from one run are.

How it measures. Every backend configuration (backend x threads x batch, each end-to-end
pipeline, each scaling point) runs in its own fresh process of this module
(``python -m poselectr.commands.bench --serve``), which loads the model and then answers
"time N runs" requests over a pipe. So that a burst of background load on a shared machine hits
every backend alike instead of whichever happened to be running, the parent interleaves them:
`--rounds` rounds, each giving every live process one burst of runs in a rotating order, with a
pause between bursts for any spinning thread pool to go to sleep. Percentiles are over all
runs; the ratios are paired: the median over rounds of (this backend's round median / the
baseline's round median). The processes wait on the pipe, idle, while another one runs. Peak RSS
is VmHWM read inside the process (not wait4's ru_maxrss, which also counts the parent's pages
carried between fork and exec), so it belongs to that one configuration. The runtime backends
import only numpy, opencv and onnxruntime (or openvino), as on a device.

What is reported (bench.json has every field, bench.md the tables):

* backends: PyTorch eager fp32 (the baseline), ONNX Runtime fp32 and int8 through the runtime's
  `PoseSession`, and, where the ``openvino`` package is installed, OpenVINO fp32, int8 (the
  same QDQ file) and bf16 (the fp32 file with a bf16 inference hint, on CPUs with AMX/AVX-512
  BF16); per (backend, threads, batch): latency p50/p90/p99/mean/min, throughput, file size,
  peak RSS, ADD(-S) 0.1d with `--data`, ratios vs PyTorch and vs ORT fp32;
* end to end: the runtime pipeline on synthetic 640x480 frames with one box (undistortion,
  crop, normalization, inference, SO(3) projection and translation decoding), time per stage;
* efficiency: executed int8 MACs (from ORT's optimized graph, so quantized ops that ORT left in
  float are not counted as int8) x 2 / p50 latency against the CPU's int8 peaks: VNNI and AMX
  from the CPU flags and clock, the same measured by a tiny VPDPBUSD/TDPBUSD loop when a C
  compiler is present, and what ORT's own int8 GEMM reaches on a 1024^3 product;
* scaling: latency against input size, graph nodes N (the dense (K+1)N x N Legendre product)
  and polynomial order K, on random-weight models of the checkpoint's shape.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

HELP = "benchmark PyTorch / ONNX Runtime / OpenVINO fp32 and int8: latency, size, RSS, FPS, efficiency"

SCHEMA = "poselectr-bench-1"
BACKENDS = ("torch-fp32", "ort-fp32", "ort-int8", "openvino-fp32", "openvino-int8", "openvino-bf16")
PAUSE_S = 0.05  # between bursts: libgomp's default spin (~300k pauses) and TBB's end well within
TARGETS = {  # issue 7: edge preset, batch 1, 2 threads
    "int8_vs_torch": 0.20,
    "int8_vs_ort_fp32": 0.40,
    "e2e_fps": 150.0,
    "vnni_fraction": 0.50,
    "int8_file_ratio": 0.30,
}


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _names(text: str) -> list[str]:
    names = [v.strip() for v in str(text).split(",") if v.strip()]
    bad = [n for n in names if n not in BACKENDS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown backend(s) {bad}; choose from {', '.join(BACKENDS)}")
    return names


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="poselectr checkpoint (.pt)")
    p.add_argument("--onnx", help="fp32 ONNX model (default: exported from the checkpoint into --out)")
    p.add_argument("--int8", help="int8 ONNX model (default: quantized from the fp32 model into --out)")
    p.add_argument("--preset", choices=("edge", "paper"),
                   help="refuse a checkpoint of another preset (default: the checkpoint's)")
    p.add_argument("--threads", type=_ints, default=[1, 2], help="intra-op thread counts (default 1,2)")
    p.add_argument("--batch", type=_ints, default=[1, 8], help="batch sizes (default 1,8)")
    p.add_argument("--runs", type=int, default=300, help="timed runs per configuration (default 300)")
    p.add_argument("--rounds", type=int, default=10,
                   help="interleaved rounds the runs are split into (default 10)")
    p.add_argument("--warmup", type=int, default=20, help="untimed runs before the first burst (default 20)")
    p.add_argument("--max-seconds", type=float, default=8.0,
                   help="time budget per configuration; slow ones do fewer runs (at least one "
                        "per round; default 8)")
    p.add_argument("--backends", type=_names, default=list(BACKENDS),
                   help="subset of " + ",".join(BACKENDS) + " (OpenVINO ones need `openvino`)")
    p.add_argument("--data", help="BOP dataset root: ADD(-S) 0.1d per backend on --split")
    p.add_argument("--split", default="test", help="split of --data to score (default test)")
    p.add_argument("--data-limit", type=int, default=0, help="evaluate at most this many crops (0: all)")
    p.add_argument("--calib-split", default="train",
                   help="split of --data to calibrate int8 on when --int8/--calib are not given")
    p.add_argument("--calib", help="int8 calibration set folder (calibration.calib_set); default: "
                   "--data crops if given, else random smooth images normalized as the runtime does")
    p.add_argument("--calib-count", type=int, default=64, help="calibration crops (default 64)")
    p.add_argument("--e2e-frames", type=int, default=300, help="frames per end-to-end run (0: skip)")
    p.add_argument("--sizes", type=_ints, default=[128, 192, 256], help="input sizes to scale over")
    p.add_argument("--nodes", type=_ints, default=[16, 64, 256, 1024],
                   help="graph node counts (squares) for the Legendre-block scaling table")
    p.add_argument("--orders", type=_ints, default=[1, 2, 3, 5, 8], help="polynomial orders K to scale over")
    p.add_argument("--scaling-runs", type=int, default=60, help="timed runs per scaling point")
    p.add_argument("--no-scaling", action="store_true", help="skip the scaling tables")
    p.add_argument("--no-probe", action="store_true",
                   help="skip the compiled VNNI/AMX peak probe and the ORT GEMM probe")
    p.add_argument("--out", default="bench", help="output folder (default ./bench)")


def run(args: argparse.Namespace) -> int:
    from runtime.errors import PoselectrError

    for name in ("warmup", "calib_count", "e2e_frames", "scaling_runs", "data_limit"):
        if getattr(args, name) < 0:
            raise PoselectrError(f"--{name.replace('_', '-')} must be >= 0")
    if args.runs < 1 or args.rounds < 1:
        raise PoselectrError("--runs and --rounds must be at least 1")
    if args.max_seconds <= 0:
        raise PoselectrError("--max-seconds must be positive")
    if args.data:
        evaluation_hook()  # fail now, not after minutes of timing, when there is no reader
    report = Bench(args).run()
    print(report["markdown"])
    print(f"written: {report['paths']['json']}  {report['paths']['markdown']}")
    return 0


# ================================================================================================
# Measurement processes, seen from the parent
# ================================================================================================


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
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # torch's OpenMP pool (and MKL's) are sized from these at import
        for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[key] = str(spec.get("threads", 1))
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "poselectr.commands.bench", "--serve"],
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


def cpu_snapshot(pids: list[int]) -> dict:
    """Machine-wide busy and steal CPU time (/proc/stat) and that of our processes [s]."""
    tick = os.sysconf("SC_CLK_TCK")
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return {}
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    steal = fields[7] if len(fields) > 7 else 0
    ours = 0
    for pid in [os.getpid(), *pids]:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            after = stat[stat.rindex(")") + 2:].split()
            ours += int(after[11]) + int(after[12])  # utime, stime
        except (OSError, ValueError, IndexError):
            pass
    return {"t": time.monotonic(), "busy": (sum(fields[:7]) - idle) / tick, "steal": steal / tick,
            "ours": ours / tick}


def background_load(a: dict, b: dict) -> dict | None:
    """Share of the machine's CPUs that other processes (and, as steal, other virtual machines)
    used while we measured: a contended measurement says so instead of passing as clean."""
    if not a or not b or b["t"] <= a["t"]:
        return None
    capacity = (b["t"] - a["t"]) * (os.cpu_count() or 1)
    other = (b["busy"] - a["busy"]) - (b["ours"] - a["ours"])
    return {"other_processes": max(other, 0.0) / capacity, "steal": (b["steal"] - a["steal"]) / capacity,
            "seconds": b["t"] - a["t"]}


def latency_stats(rounds: list[list[float]]) -> dict:
    """Percentiles [ms] over every run, and the per-round medians the paired ratios use."""
    import numpy as np

    lat = np.concatenate([np.asarray(r, float) for r in rounds if r])
    out = {f"p{q}": float(np.percentile(lat, q)) for q in (10, 50, 90, 99)}
    out.update(mean=float(lat.mean()), min=float(lat.min()), runs=int(lat.size),
               round_medians=[float(np.median(r)) for r in rounds if r])
    return out


def paired_ratio(a: dict, b: dict) -> float | None:
    """Median over rounds of a's round median / b's round median (same round index)."""
    import numpy as np

    n = min(len(a["round_medians"]), len(b["round_medians"]))
    if n == 0:
        return None
    return float(np.median([a["round_medians"][i] / b["round_medians"][i] for i in range(n)]))


# ================================================================================================
# The parent: exports, starts the measurement processes, collects and writes the tables.
# ================================================================================================


class Bench:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs = self.out / "logs"
        self.skipped: list[dict] = []

    def run(self) -> dict:
        from poselectr.checkpoint import model_from_checkpoint

        a = self.args
        t_start = time.perf_counter()
        model, cfg, ckpt = model_from_checkpoint(a.checkpoint, expect_preset=a.preset)
        self.model, self.cfg, self.ckpt = model, cfg, ckpt
        self.meta = metadata_from_checkpoint(cfg, ckpt)
        machine = machine_info(max(a.threads))
        files = self.models()
        macs_total = count_model_macs(model, cfg.model.input_size)
        breakdown = mac_breakdown(files["int8"])
        backends = [b for b in a.backends if b in available_backends(machine)]
        for b in a.backends:
            if b not in backends:
                self.skipped.append({"what": b, "reason": unavailable_reason(b, machine)})
        rows = self.latency_table(backends, files)
        accuracy = self.accuracy(backends, files) if a.data else None
        for r in rows:
            r["accuracy_add_s_0.1d"] = (accuracy or {}).get(r["backend"], {}).get("mean_add_or_adds")
        probe = self.probes(machine) if not a.no_probe else {"skipped": "--no-probe"}
        efficiency = efficiency_table(rows, breakdown, machine, probe)
        e2e = self.end_to_end(files) if a.e2e_frames else []
        scaling = self.scaling() if not a.no_scaling else {}
        sizes = {k: Path(v).stat().st_size for k, v in files.items()}
        report: dict[str, Any] = {
            "schema": SCHEMA,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "machine": machine,
            "model": {
                "checkpoint": str(a.checkpoint),
                "preset": cfg.preset,
                "variant": cfg.variant,
                "config": cfg.to_dict()["model"],
                "parameters": int(sum(p.numel() for p in model.parameters())),
                "macs": macs_total,
                "macs_onnx": breakdown,
                "graph_nodes": cfg.model.grid_size() ** 2,
                "objects": len(self.meta.objects),
                "files": {k: {"path": str(v), "bytes": sizes[k]} for k, v in files.items()},
                "file_ratio_int8_vs_fp32": sizes["int8"] / sizes["fp32"],
                "calibration": self.calibration_source,
            },
            "settings": {
                "threads": a.threads, "batch": a.batch, "runs": a.runs, "rounds": a.rounds,
                "warmup": a.warmup, "max_seconds": a.max_seconds, "backends": a.backends,
                "data": a.data, "e2e_frames": a.e2e_frames,
                "inputs": "standard normal (B,3,S,S) float32, seed 0; obj_index 0",
            },
            "backends": rows,
            "accuracy": accuracy,
            "probe": probe,
            "efficiency": efficiency,
            "e2e": e2e,
            "scaling": scaling,
            "skipped": self.skipped,
        }
        report["contention"] = contention(report)
        report["targets"] = targets(report)
        report["seconds"] = round(time.perf_counter() - t_start, 1)
        report["markdown"] = markdown(report)
        paths = {"json": str(self.out / "bench.json"), "markdown": str(self.out / "bench.md")}
        report["paths"] = paths
        Path(paths["json"]).write_text(json.dumps(report, indent=1, default=_json_default))
        Path(paths["markdown"]).write_text(report["markdown"])
        return report

    # --- models -------------------------------------------------------------------------------

    def models(self) -> dict[str, Path]:
        """The fp32 and int8 ONNX files: given, or exported/quantized into --out."""
        from export.quantize import read_metadata
        from runtime.errors import PoselectrError

        a = self.args
        self.calibration_source = "given int8 model" if a.int8 else None
        fp32 = Path(a.onnx) if a.onnx else self.out / "model.onnx"
        if not a.onnx:
            from export.onnx_export import export_onnx

            export_onnx(self.model, self.meta, fp32)
        int8 = Path(a.int8) if a.int8 else self.out / "model.int8.onnx"
        if not a.int8:
            from export.quantize import quantize_int8

            images, index, source = self.calibration_crops()
            quantize_int8(fp32, int8, images, index, method="minmax")
            self.calibration_source = source
        for p in (fp32, int8):
            if not p.is_file():
                raise PoselectrError(f"model file {p} does not exist")
            meta = read_metadata(p)
            if meta.input_size != self.meta.input_size or len(meta.objects) != len(self.meta.objects):
                raise PoselectrError(
                    f"{p} takes {meta.input_size}px crops of {len(meta.objects)} objects but the "
                    f"checkpoint {a.checkpoint} is {self.meta.input_size}px, "
                    f"{len(self.meta.objects)} objects; give models exported from this checkpoint")
        return {"checkpoint": Path(a.checkpoint), "fp32": fp32, "int8": int8}

    def calibration_crops(self):
        """(images (N,3,S,S) float32, obj_index (N,) int64, description)."""
        import numpy as np

        a = self.args
        S = self.meta.input_size
        n = max(a.calib_count, 1)
        if a.calib:
            from calibration.calib_set import load_calibration_set

            cs = load_calibration_set(a.calib, S, expected_mean=self.meta.mean,
                                      expected_std=self.meta.std, expected_colour=self.meta.colour)
            return (np.asarray(cs.images, np.float32), np.asarray(cs.obj_index, np.int64),
                    f"calibration set {a.calib} ({len(cs)} crops, sha256 {cs.sha256[:12]})")
        if a.data:
            images, index = [], []
            # calibrate on another split than the one scored, as a deployment would
            batches, _ = evaluation_set(a.data, self.cfg, self.meta, a.calib_split, n)
            for b in batches():
                images.append(np.asarray(b["image"], np.float32))
                index.append(np.asarray(b["obj_index"], np.int64))
            images, index = np.concatenate(images)[:n], np.concatenate(index)[:n]
            return images, index, f"{len(images)} crops of {a.data}/{a.calib_split}"
        images = random_crops(self.meta, n, seed=1)
        index = np.arange(len(images), dtype=np.int64) % len(self.meta.objects)
        return (images, index, f"{len(images)} random smooth 8-bit images normalized by the "
                "runtime's Normalizer (no dataset given: ranges are not a trained model's)")

    # --- measurements -------------------------------------------------------------------------

    def _run(self, workers: list[Worker], runs: int, max_seconds: float | None = None,
             warmup: int | None = None) -> list[Worker]:
        a = self.args
        return interleave(workers, runs, min(a.rounds, runs), a.warmup if warmup is None else warmup,
                          a.max_seconds if max_seconds is None else max_seconds, self.skipped)

    def latency_table(self, backends: list[str], files: dict[str, Path]) -> list[dict]:
        a = self.args
        rows = []
        for batch in a.batch:  # one group of processes per batch size, interleaved
            workers = []
            for backend in backends:
                for t in a.threads:
                    spec = backend_spec(backend, files, t, batch, self.meta.input_size)
                    workers.append(Worker(f"{backend}-t{t}-b{batch}", spec, self.logs))
            for w in self._run(workers, a.runs):
                rows.append(latency_row(w, model_file(w.spec["backend"], files)))
        by_key = {(r["backend"], r["threads"], r["batch"]): r for r in rows}
        for r in rows:
            base = by_key.get(("torch-fp32", r["threads"], r["batch"]))
            fp32 = by_key.get(("ort-fp32", r["threads"], r["batch"]))
            r["ratio_vs_torch"] = paired_ratio(r["latency_ms"], base["latency_ms"]) if base else None
            r["ratio_vs_ort_fp32"] = paired_ratio(r["latency_ms"], fp32["latency_ms"]) if fp32 else None
            r["speedup_vs_torch"] = 1 / r["ratio_vs_torch"] if r["ratio_vs_torch"] else None
        return rows

    def end_to_end(self, files: dict[str, Path]) -> list[dict]:
        a = self.args
        plan = [(p, t, True) for p in ("int8", "fp32") for t in a.threads]
        plan.append(("int8", max(a.threads), False))
        workers = [Worker(f"e2e-ort-{p}-t{t}-{'undistort' if u else 'rectified'}",
                          {"setup": "pipeline", "path": str(files[p]), "threads": t, "undistort": u,
                           "backend": f"ort-{p}"}, self.logs)
                   for p, t, u in plan]
        rows = []
        for w in self._run(workers, a.e2e_frames, warmup=max(a.warmup, 10)):
            lat = latency_stats(w.rounds)
            rows.append({
                "backend": w.spec["backend"], "threads": w.spec["threads"],
                "undistort": w.spec["undistort"], "frames": lat["runs"],
                "fps": 1e3 / lat["mean"], "fps_p50": 1e3 / lat["p50"],
                "frame_ms": {k: lat[k] for k in ("p10", "p50", "p90", "p99", "mean", "min")},
                "stage_ms": w.final.get("stage_ms"), "frame": w.info.get("frame"),
                "rss_peak_mb": w.final.get("rss_peak_mb"), "background_cpu": w.load,
            })
        return rows

    def probes(self, machine: dict) -> dict:
        a = self.args
        probe: dict[str, Any] = {"compiled": compiled_peak_probe(self.logs, machine, max(a.threads))}
        size = 1024
        workers = [Worker(f"gemm-t{t}", {"setup": "gemm", "threads": t, "size": size}, self.logs)
                   for t in a.threads]
        done = interleave(workers, 20, 4, 3, 4.0, self.skipped)
        probe["ort_int8_gemm"] = {
            str(w.spec["threads"]): {"gmacs": size ** 3 / (min(min(r) for r in w.rounds) * 1e-3) / 1e9,
                                     "size": size, "note": "best of 20 runs, MatMulInteger u8 x s8"}
            for w in done}
        return probe

    def accuracy(self, backends: list[str], files: dict[str, Path]) -> dict:
        """ADD(-S) 0.1d per backend on the held-out set (`--data`), all on the same crops."""
        from poselectr.evaluate import predict, score

        a = self.args
        batches, points = evaluation_set(a.data, self.cfg, self.meta, a.split, a.data_limit or None)
        out = {}
        for backend in backends:
            predictor = make_predictor(backend, self.model, model_file(backend, files), max(a.threads))
            summary = score(predict(predictor, batches(), self.meta.translation, self.meta.rotation),
                            list(self.meta.objects), points)
            out[backend] = {"mean_add_or_adds": summary["mean"]["add_or_adds"],
                            "per_object": {k: v["add_or_adds"] for k, v in summary["per_object"].items()},
                            "n": summary["mean"]["n"]}
        ref = out.get("torch-fp32")
        for v in out.values():
            v["change_vs_torch"] = v["mean_add_or_adds"] - ref["mean_add_or_adds"] if ref else None
        return out

    def scaling(self) -> dict:
        """Latency vs input size, order and graph nodes; random weights of the checkpoint's shape."""
        import dataclasses

        from runtime.errors import PoselectrError

        a = self.args
        base = self.cfg.model
        out: dict[str, Any] = {"threads": max(a.threads), "batch": 1, "weights": "random (seed 0)"}
        folder = self.out / "scaling"
        folder.mkdir(exist_ok=True)
        for key, values, field in (("input_size", a.sizes, "input_size"),
                                   ("order", a.orders, "graph_order")):
            rows = []
            for v in values:
                try:
                    mcfg = dataclasses.replace(base, **{field: v})
                except PoselectrError as e:
                    self.skipped.append({"what": f"scaling {field} {v}", "reason": str(e)})
                    continue
                row = self.scaling_point(f"{key}{v}", mcfg, folder)
                if row:
                    rows.append(row)
            out[key] = rows
        out["nodes"] = self.node_scaling(folder, out["input_size"])
        return out

    def scaling_point(self, label: str, mcfg, folder: Path) -> dict | None:
        import dataclasses

        import numpy as np
        import torch

        from export.onnx_export import export_onnx
        from export.quantize import quantize_int8
        from poselectr.models import build_model

        a = self.args
        t = max(a.threads)
        torch.manual_seed(0)
        model = build_model(mcfg).eval()
        meta = dataclasses.replace(self.meta, input_size=mcfg.input_size,
                                   model_config=dataclasses.asdict(mcfg))
        fp32, int8 = folder / f"{label}.onnx", folder / f"{label}.int8.onnx"
        export_onnx(model, meta, fp32)
        imgs = random_crops(meta, 16, seed=2)
        quantize_int8(fp32, int8, imgs, np.zeros(len(imgs), np.int64))
        S = mcfg.input_size
        specs = {
            "torch-fp32": {"setup": "torch", "model_config": dataclasses.asdict(mcfg), "threads": t,
                           "batch": 1, "input_size": S},
            "ort-fp32": {"setup": "ort", "path": str(fp32), "threads": t, "batch": 1, "input_size": S},
            "ort-int8": {"setup": "ort", "path": str(int8), "threads": t, "batch": 1, "input_size": S},
        }
        workers = [Worker(f"scaling-{label}-{k}", dict(v, backend=k), self.logs) for k, v in specs.items()]
        ok = self._run(workers, a.scaling_runs, min(a.max_seconds, 4.0), min(a.warmup, 10))
        done = {w.spec["backend"]: latency_stats(w.rounds) for w in ok}
        if len(done) < 3:
            return None
        graph = graph_block_macs(mcfg)
        total = count_model_macs(model, S)
        row = {"input_size": S, "graph_nodes": mcfg.grid_size() ** 2, "order": mcfg.graph_order,
               "macs": total, "graph_block_macs": graph, "graph_block_mac_share": graph / total,
               **{k: v["p50"] for k, v in done.items()},
               "int8_vs_torch": paired_ratio(done["ort-int8"], done["torch-fp32"]),
               "int8_vs_ort_fp32": paired_ratio(done["ort-int8"], done["ort-fp32"]),
               "int8_bytes": int8.stat().st_size, "fp32_bytes": fp32.stat().st_size,
               "background_cpu": ok[0].load}
        return row

    def node_scaling(self, folder: Path, size_rows: list[dict]) -> dict:
        """The graph block alone (graph_layers x PolynomialGraphConv) at N nodes, and its share
        of the preset's model if only N changed (the rest of the model timed at the preset)."""
        import warnings

        import torch

        from poselectr.layers import PolynomialGraphConv

        a = self.args
        m = self.cfg.model
        t = max(a.threads)
        rows = []
        for n in a.nodes:
            side = int(round(n ** 0.5))
            if side * side != n:
                self.skipped.append({"what": f"scaling nodes {n}", "reason": "N must be a square (a grid)"})
                continue
            torch.manual_seed(0)
            block = torch.nn.Sequential(*[
                PolynomialGraphConv(dim=m.dim, grid=(side, side), order=m.graph_order,
                                    basis=m.graph_basis)
                for _ in range(m.graph_layers)]).eval()
            path = folder / f"graph_n{n}.onnx"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(block, (torch.randn(1, n, m.dim),), str(path), input_names=["x"],
                                  output_names=["y"], opset_version=17, dynamo=False)
            common = {"threads": t, "nodes": n, "dim": m.dim}
            workers = [
                Worker(f"block-n{n}-ort", {"setup": "block-ort", "path": str(path),
                                           "backend": "ort-fp32", **common}, self.logs),
                Worker(f"block-n{n}-torch", {"setup": "block-torch", "order": m.graph_order,
                                             "basis": m.graph_basis, "layers": m.graph_layers,
                                             "backend": "torch-fp32", **common}, self.logs)]
            ok = self._run(workers, a.scaling_runs, min(a.max_seconds, 4.0), min(a.warmup, 10))
            done = {w.spec["backend"]: latency_stats(w.rounds) for w in ok}
            if len(done) < 2:
                continue
            k1 = m.graph_order + 1
            rows.append({"graph_nodes": n, "grid": side,
                         "propagation_macs": m.graph_layers * k1 * n * n * m.dim,
                         "projection_macs": m.graph_layers * k1 * n * m.dim * m.dim,
                         "head_first_linear_params": n * m.dim * m.head_hidden,
                         **{k: v["p50"] for k, v in done.items()}, "background_cpu": ok[0].load})
        n0 = m.grid_size() ** 2
        preset_row = next((r for r in size_rows if r["input_size"] == m.input_size), None)
        at_n0 = next((r for r in rows if r["graph_nodes"] == n0), None)
        if preset_row and at_n0:
            for backend in ("ort-fp32", "torch-fp32"):
                rest = preset_row[backend] - at_n0[backend]
                for r in rows:
                    r[f"share_{backend}"] = r[backend] / (rest + r[backend]) if rest > 0 else None
            rest_macs = preset_row["macs"] - preset_row["graph_block_macs"]
            for r in rows:
                g = r["propagation_macs"] + r["projection_macs"]
                r["share_macs"] = g / (rest_macs + g)
        dominates = [r["graph_nodes"] for r in rows if (r.get("share_ort-fp32") or 0) > 0.5]
        return {"rows": rows, "preset_nodes": n0, "dim": m.dim, "order": m.graph_order,
                "layers": m.graph_layers,
                "dominates_from_nodes": min(dominates) if dominates else None,
                "propagation_exceeds_projection_from_nodes": m.dim}


def backend_spec(backend: str, files: dict[str, Path], threads: int, batch: int, size: int) -> dict:
    """The measurement-process spec of one table backend."""
    common = {"backend": backend, "threads": threads, "batch": batch, "input_size": size}
    if backend == "torch-fp32":
        return {"setup": "torch", "checkpoint": str(files["checkpoint"]), **common}
    if backend.startswith("ort"):
        return {"setup": "ort", "path": str(model_file(backend, files)), **common}
    return {"setup": "openvino", "path": str(model_file(backend, files)),
            "precision": "bf16" if backend.endswith("bf16") else "f32", **common}


def latency_row(w: Worker, path: Path) -> dict:
    s = w.spec
    lat = latency_stats(w.rounds)
    rss_peak = w.final.get("rss_peak_mb")
    rss_import = w.info.get("rss_after_import_mb")
    return {
        "backend": s["backend"],
        "precision": s["backend"].split("-")[1],
        "threads": s["threads"],
        "batch": s["batch"],
        "runs": lat["runs"],
        "latency_ms": lat,
        # images per second: batch over the mean latency (p50 would flatter a noisy machine)
        "throughput_ips": s["batch"] * 1e3 / lat["mean"],
        "file_bytes": Path(path).stat().st_size,
        "rss_peak_mb": rss_peak,
        "rss_after_import_mb": rss_import,
        "rss_model_mb": rss_peak - rss_import if rss_peak and rss_import else None,
        "load_s": w.info.get("load_s"),
        "background_cpu": w.load,
        "runtime_precision": w.info.get("precision"),
        "versions": w.info.get("versions", {}),
    }


# ================================================================================================
# Pieces the parent uses (and the scripts in benchmarks/ reuse)
# ================================================================================================


def metadata_from_checkpoint(cfg, ckpt: dict):
    """The runtime metadata for a checkpoint (objects, input size, translation mode, config)."""
    import dataclasses

    from poselectr import __version__
    from runtime.errors import PoselectrError
    from runtime.metadata import ModelMetadata, ObjectInfo

    objs = ckpt.get("objects") or []
    if not objs:
        raise PoselectrError("the checkpoint lists no objects; it cannot be exported for the runtime")
    objects = tuple(
        ObjectInfo(obj_id=int(o["obj_id"]), name=str(o["name"]), diameter=float(o["diameter"]),
                   symmetric=bool(o["symmetric"]), bbox_min=tuple(float(v) for v in o["bbox_min"]),
                   bbox_size=tuple(float(v) for v in o["bbox_size"]))
        for o in objs)
    return ModelMetadata(input_size=cfg.model.input_size, objects=objects,
                         translation=cfg.model.translation, preset=cfg.preset, variant=cfg.variant,
                         model_config=dataclasses.asdict(cfg.model), version=__version__)


def random_crops(meta, n: int, seed: int = 0):
    """(n, 3, S, S) float32: smooth random 8-bit images through the runtime's Normalizer."""
    import cv2
    import numpy as np

    from runtime.preprocess import Normalizer

    rng = np.random.default_rng(seed)
    S = meta.input_size
    crops = np.empty((n, S, S, 3), np.uint8)
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (S, S, 3), dtype=np.uint8), (0, 0),
                               float(rng.uniform(1.0, 4.0))).astype(np.float32)
        # stretch back to the full 8-bit range the blur narrowed, as photographs span it
        lo, hi = img.min(), img.max()
        crops[i] = np.clip((img - lo) * (255.0 / max(hi - lo, 1.0)), 0, 255).astype(np.uint8)
    return Normalizer(meta)(crops)


def model_file(backend: str, files: dict[str, Path]) -> Path:
    if backend == "torch-fp32":
        return files["checkpoint"]
    return files["int8"] if backend.endswith("int8") else files["fp32"]


def available_backends(machine: dict) -> list[str]:
    out = ["torch-fp32", "ort-fp32", "ort-int8"]
    if machine["versions"].get("openvino"):
        out += ["openvino-fp32", "openvino-int8"]
        if {"amx_bf16", "avx512_bf16"} & set(machine["cpu"]["flags"]):
            out.append("openvino-bf16")
    return out


def unavailable_reason(backend: str, machine: dict) -> str:
    if backend.startswith("openvino") and not machine["versions"].get("openvino"):
        return "openvino is not installed (pip install openvino)"
    return "this CPU has neither AMX-BF16 nor AVX512_BF16"


def make_predictor(backend: str, model, path: Path, threads: int):
    """fn(images (B,3,S,S) float32, obj_index (B,) int64) -> (B, 12), for evaluate.predict."""
    import numpy as np

    if backend == "torch-fp32":
        import torch

        torch.set_num_threads(threads)

        def torch_predict(images, obj_index):
            with torch.inference_mode():
                return model(torch.from_numpy(images), torch.from_numpy(obj_index)).numpy()

        return torch_predict
    if backend.startswith("ort"):
        from runtime.session import PoseSession

        return PoseSession(path, threads=threads).infer
    import openvino as ov

    from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT

    compiled = ov.Core().compile_model(
        str(path), "CPU", ov_config(threads, "bf16" if backend.endswith("bf16") else "f32"))

    def ov_predict(images, obj_index):
        res = compiled({INPUT_IMAGE: images, INPUT_OBJECT: obj_index})
        return np.asarray(res[compiled.output(0)], np.float32)

    return ov_predict


def evaluation_hook():
    """The held-out dataset module, or PoselectrError saying why there is none.

    `--data` meets poselectr/data/dataset.py only through here and `evaluation_set`, so that
    its API can change without touching the rest of the benchmark.
    """
    from runtime.errors import PoselectrError

    try:
        from poselectr.data import dataset
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("poselectr.data"):
            raise PoselectrError("--data needs the dataset reader poselectr.data.dataset, which this "
                                 "install does not have yet; run without --data") from None
        raise
    return dataset


def evaluation_set(data: str, cfg, meta, split: str = "test", limit: int | None = None,
                   batch_size: int = 64):
    """(batches_fn, points) for `evaluate.predict` / `evaluate.score` on a BOP split.

    The crops `poselectr eval` scores (ground-truth boxes, no jitter, a seeded subset when
    `limit`): batches_fn() yields dicts with image (B,3,S,S), obj_index, obj_id, K, box, R, t,
    scene_id, im_id; points maps obj_id -> (m, 3) model points [m].
    """
    evaluation_hook()
    from poselectr.commands.common import eval_dataset, model_points
    from poselectr.train import iterate

    ids = [o.obj_id for o in meta.objects]
    ds = eval_dataset(Path(data), split, ids, cfg.model.input_size, cfg.model.translation, limit or 0)
    points = model_points(ds.reader, ids)
    return (lambda: iterate(ds, batch_size)), points


def count_model_macs(model, input_size: int) -> int:
    from poselectr.profile import count_macs

    return int(count_macs(model, input_size))


def graph_block_macs(mcfg) -> int:
    """MACs of the graph block: propagation (K+1)N^2 D and projection (K+1)N D^2 per layer."""
    n = mcfg.grid_size() ** 2
    k1 = mcfg.graph_order + 1
    return mcfg.graph_layers * (k1 * n * n * mcfg.dim + k1 * n * mcfg.dim * mcfg.dim)


FLOAT_KERNELS = {"Conv", "MatMul", "Gemm", "FusedConv", "FusedGemm", "FusedMatMul", "NchwcConv"}


def mac_breakdown(int8_path: Path) -> dict:
    """MACs of the Conv/MatMul/Gemm nodes of a QDQ model (batch 1), split by how they execute.

    ``int8_qdq``: nodes the quantizer wrapped in QDQ; ``int8_executed``: those ORT fused into
    an integer kernel in its optimized graph. A QDQ node ORT could not fuse (it keeps its name
    as a float kernel) runs as DequantizeLinear + the float kernel.
    """
    import tempfile

    import onnx
    import onnxruntime as ort
    from onnx import shape_inference

    proto = onnx.load(str(int8_path))
    for inp in proto.graph.input:
        for d in inp.type.tensor_type.shape.dim:
            if not d.HasField("dim_value"):
                d.dim_value = 1
    proto = shape_inference.infer_shapes(proto)
    shapes = {}
    for vi in list(proto.graph.value_info) + list(proto.graph.input) + list(proto.graph.output):
        shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else 1
                           for d in vi.type.tensor_type.shape.dim]
    for init in proto.graph.initializer:
        shapes[init.name] = list(init.dims)
    producer = {o: n for n in proto.graph.node for o in n.output}

    def src_shape(name: str) -> list[int] | None:
        while name not in shapes and name in producer and producer[name].op_type == "DequantizeLinear":
            name = producer[name].input[0]  # a DQ has its input's shape
        return shapes.get(name)

    nodes = []
    for n in proto.graph.node:
        if n.op_type not in ("Conv", "MatMul", "Gemm"):
            continue
        out, a, w = shapes.get(n.output[0]), src_shape(n.input[0]), src_shape(n.input[1])
        if out is None or a is None or w is None:
            continue
        size = 1
        for d in out:
            size *= d
        if n.op_type == "Conv":
            k = 1
            for d in w[1:]:
                k *= d
        elif n.op_type == "MatMul":
            k = a[-1]
        else:
            trans_a = next((at.i for at in n.attribute if at.name == "transA"), 0)
            k = a[0] if trans_a else a[-1]
        qdq = any(i in producer and producer[i].op_type == "DequantizeLinear" for i in n.input[:2])
        nodes.append({"name": n.name, "op": n.op_type, "macs": int(size * k), "qdq": qdq})
    with tempfile.TemporaryDirectory() as tmp:
        so = ort.SessionOptions()
        so.optimized_model_filepath = str(Path(tmp) / "opt.onnx")
        so.log_severity_level = 3
        so.intra_op_num_threads = 1
        ort.InferenceSession(str(int8_path), so, providers=["CPUExecutionProvider"])
        opt = onnx.load(so.optimized_model_filepath)
    still_float = {n.name for n in opt.graph.node if n.op_type in FLOAT_KERNELS}
    for nd in nodes:
        nd["int8_executed"] = nd["qdq"] and nd["name"] not in still_float
    opt_ops: dict[str, int] = {}
    for n in opt.graph.node:
        opt_ops[n.op_type] = opt_ops.get(n.op_type, 0) + 1
    return {
        "total": sum(nd["macs"] for nd in nodes),
        "int8_qdq": sum(nd["macs"] for nd in nodes if nd["qdq"]),
        "int8_executed": sum(nd["macs"] for nd in nodes if nd["int8_executed"]),
        "float": sum(nd["macs"] for nd in nodes if not nd["int8_executed"]),
        "qdq_but_float": [nd["name"] for nd in nodes if nd["qdq"] and not nd["int8_executed"]],
        "float_nodes": [nd["name"] for nd in nodes if not nd["qdq"]],
        "ort_optimized_op_counts": dict(sorted(opt_ops.items(), key=lambda kv: -kv[1])),
    }


# --- the machine ----------------------------------------------------------------------------


def machine_info(threads: int) -> dict:
    import platform
    import subprocess

    flags: list[str] = []
    model = ""
    mhz = []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "flags" and not flags:
                flags = value.split()
            elif key == "model name" and not model:
                model = value.strip()
            elif key == "cpu MHz":
                mhz.append(float(value))
    except (OSError, ValueError):
        pass
    max_mhz = None
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("CPU max MHz:"):
                max_mhz = float(line.split(":", 1)[1])
    except (OSError, ValueError, subprocess.SubprocessError):
        pass
    wanted = ("avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16",
              "amx_tile", "amx_int8", "amx_bf16")
    versions = {"python": platform.python_version()}
    for mod in ("torch", "onnxruntime", "onnx", "numpy", "opencv-python-headless", "openvino"):
        versions[mod] = _version_of(mod)
    return {
        "cpu": {"model": model, "logical_cpus": os.cpu_count() or 1,
                "flags": [f for f in wanted if f in flags],
                "cpuinfo_mhz": max(mhz) if mhz else None, "lscpu_max_mhz": max_mhz,
                "hypervisor": "hypervisor" in flags},
        "platform": platform.platform(),
        "versions": versions,
        "threads_max": threads,
        "load_average": list(os.getloadavg()),
    }


def _version_of(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


PEAK_C = r"""
// int8 peak probe. Best of REPS repetitions of: the clock from a dependent imul chain (3-cycle
// latency on Intel and AMD cores); VPDPBUSD throughput with 12 independent accumulators
// (latency 5 x 2 ports < 12); AMX TDPBUSD with 4 accumulator tiles. Preemption on a shared
// machine only lowers a rate, so the best repetition is the closest to the hardware's.
#include <immintrin.h>
#include <stdio.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#include <sys/syscall.h>
static double now(void){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
#define DP(c) c = DPBUSD(c, a, b)
int main(int argc, char** argv){
  long iters = argc > 1 ? atol(argv[1]) : 20000000L;
  int reps = argc > 2 ? atoi(argv[2]) : 5;
  double ghz = 0, vnni = 0, amx = -1; int ok = 1;
  for (int rep = 0; rep < reps; rep++) {
    long x = 1, y = 3; double t0 = now();
    for (long i = 0; i < iters; i++) {
      __asm__ volatile("imul %1, %0\n\timul %1, %0\n\timul %1, %0\n\timul %1, %0" : "+r"(x) : "r"(y));
    }
    double g = iters * 12.0 / (now() - t0) / 1e9; if (g > ghz) ghz = g;
    VEC a = SET1(1), b = SET1(2);
    VEC c0=ZERO,c1=ZERO,c2=ZERO,c3=ZERO,c4=ZERO,c5=ZERO,c6=ZERO,c7=ZERO,c8=ZERO,c9=ZERO,c10=ZERO,c11=ZERO;
    t0 = now();
    for (long i = 0; i < iters; i++) { DP(c0);DP(c1);DP(c2);DP(c3);DP(c4);DP(c5);DP(c6);DP(c7);DP(c8);DP(c9);DP(c10);DP(c11); }
    double v = iters * 12.0 * LANES_MACS / (now() - t0) / 1e9; if (v > vnni) vnni = v;
    VEC s = ADD(ADD(ADD(c0,c1),ADD(c2,c3)),ADD(ADD(ADD(c4,c5),ADD(c6,c7)),ADD(ADD(c8,c9),ADD(c10,c11))));
    int32_t lanes[16]; memcpy(lanes, &s, sizeof(int32_t) * (LANES_MACS / 4)); ok &= lanes[0] != 0;
#ifdef WITH_AMX
    typedef struct { uint8_t palette, start; uint8_t r[14]; uint16_t colsb[16]; uint8_t rows[16]; } cfg_t;
    if (syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0) {
      cfg_t cfg; memset(&cfg, 0, sizeof cfg); cfg.palette = 1;
      for (int i = 0; i < 8; i++) { cfg.colsb[i] = 64; cfg.rows[i] = 16; }
      _tile_loadconfig(&cfg);
      static int8_t buf[16 * 64]; memset(buf, 1, sizeof buf);
      _tile_loadd(4, buf, 64); _tile_loadd(5, buf, 64); _tile_loadd(6, buf, 64); _tile_loadd(7, buf, 64);
      _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
      long n = iters / 8; t0 = now();
      for (long i = 0; i < n; i++) { _tile_dpbusd(0,4,6); _tile_dpbusd(1,4,7); _tile_dpbusd(2,5,6); _tile_dpbusd(3,5,7); }
      double m = n * 4.0 * 16 * 16 * 64 / (now() - t0) / 1e9; if (m > amx) amx = m;
      _tile_release();
    }
#endif
  }
  printf("{\"clock_ghz\": %.3f, \"vnni_gmacs\": %.2f, \"amx_gmacs\": %.1f, \"lanes_ok\": %d}\n",
         ghz, vnni, amx, ok);
  return 0;
}
"""


def compiled_peak_probe(work: Path, machine: dict, threads: int) -> dict:
    """Measure the clock and the VNNI/AMX int8 MAC rate per core with a tiny C loop.

    For n = 1 and `threads`: n copies run at once (one per core), so the totals include
    whatever the cores share. Needs a C compiler (`cc`); without one, returns why not.
    """
    import shutil
    import subprocess

    flags = set(machine["cpu"]["flags"])
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        return {"skipped": "no C compiler (cc) found"}
    if "avx512_vnni" in flags:
        defs = ["-DVEC=__m512i", "-DSET1=_mm512_set1_epi8", "-DZERO=_mm512_setzero_si512()",
                "-DDPBUSD=_mm512_dpbusd_epi32", "-DADD=_mm512_add_epi32", "-DLANES_MACS=64"]
        isa, kind = ["-mavx512f", "-mavx512vnni"], "AVX-512 VNNI VPDPBUSD zmm"
    elif "avx_vnni" in flags:
        defs = ["-DVEC=__m256i", "-DSET1=_mm256_set1_epi8", "-DZERO=_mm256_setzero_si256()",
                "-DDPBUSD=_mm256_dpbusd_avx_epi32", "-DADD=_mm256_add_epi32", "-DLANES_MACS=32"]
        isa, kind = ["-mavx2", "-mavxvnni"], "AVX-VNNI VPDPBUSD ymm"
    else:
        return {"skipped": "no VNNI on this CPU (no avx512_vnni / avx_vnni flag)"}
    if "amx_int8" in flags:
        defs.append("-DWITH_AMX")
        isa += ["-mamx-tile", "-mamx-int8"]
    work.mkdir(parents=True, exist_ok=True)
    src, exe = work / "peak_probe.c", work / "peak_probe"
    src.write_text(PEAK_C)
    build = subprocess.run([cc, "-O2", *isa, *defs, "-o", str(exe), str(src)],
                           capture_output=True, text=True)
    if build.returncode != 0:
        return {"skipped": f"{cc} could not build the probe: {build.stderr.strip()[-300:]}"}
    results = {}
    for n in sorted({1, threads}):
        procs = [subprocess.Popen([str(exe), "20000000", "5"], stdout=subprocess.PIPE, text=True)
                 for _ in range(n)]
        outs = [json.loads(p.communicate(timeout=300)[0]) for p in procs]
        r = {"copies": n, "clock_ghz": max(o["clock_ghz"] for o in outs),
             "vnni_gmacs_total": sum(o["vnni_gmacs"] for o in outs),
             "amx_gmacs_total": sum(o["amx_gmacs"] for o in outs) if outs[0]["amx_gmacs"] > 0 else None}
        r["vnni_macs_per_cycle_per_core"] = r["vnni_gmacs_total"] / n / r["clock_ghz"]
        if r["amx_gmacs_total"]:
            r["amx_macs_per_cycle_per_core"] = r["amx_gmacs_total"] / n / r["clock_ghz"]
        results[str(n)] = r
    return {"instruction": kind, "amx": "amx_int8" in flags, "by_copies": results,
            "note": "best of 5 repetitions per copy; copies run at once, one per core"}


def int8_peaks(machine: dict, probe: dict, cores: int) -> dict:
    """Theoretical int8 MAC/s peaks of `cores` cores, with where each number comes from."""
    flags = set(machine["cpu"]["flags"])
    comp = probe.get("compiled") if isinstance(probe, dict) else None
    measured = None
    if comp and "by_copies" in comp:
        measured = comp["by_copies"].get(str(cores))
    cpu = machine["cpu"]
    clocks = [r["clock_ghz"] for r in (comp or {}).get("by_copies", {}).values()]
    if clocks:
        ghz, clock_src = max(clocks), "measured: dependent imul chain in the probe (best repetition)"
    elif cpu.get("lscpu_max_mhz"):
        ghz, clock_src = cpu["lscpu_max_mhz"] / 1e3, "lscpu CPU max MHz"
    elif cpu.get("cpuinfo_mhz"):
        ghz, clock_src = cpu["cpuinfo_mhz"] / 1e3, "/proc/cpuinfo cpu MHz (nominal; turbo may be higher)"
    else:
        ghz, clock_src = None, "unknown"
    if "avx512_vnni" in flags:
        per_cycle, isa = 128, ("AVX-512 VNNI: VPDPBUSD zmm = 16 lanes x 4 u8*s8 = 64 MACs, on 2 "
                               "ports (p0+p5: Xeon Scalable with 2 FMA units; 1-FMA SKUs have 64)")
    elif "avx_vnni" in flags:
        per_cycle, isa = 64, "AVX-VNNI: VPDPBUSD ymm = 32 MACs, 2 ports"
    elif "avx2" in flags:
        per_cycle, isa = 32, ("AVX2, no VNNI: VPMADDUBSW + VPMADDWD = 32 MACs per 2 multiply-port "
                              "slots, 2 ports; u8s8 can saturate in the int16 step")
    else:
        per_cycle, isa = None, "no AVX2: no int8 SIMD peak assumed"
    out: dict[str, Any] = {"cores": cores, "clock_ghz": ghz, "clock_source": clock_src,
                           "vnni": None, "amx": None, "measured": None}
    if per_cycle and ghz:
        out["vnni"] = {"macs_per_cycle_per_core": per_cycle, "source": isa,
                       "gmacs": per_cycle * cores * ghz, "gops": 2 * per_cycle * cores * ghz}
    if "amx_int8" in flags and ghz:
        out["amx"] = {"macs_per_cycle_per_core": 1024,
                      "source": "AMX TDPBUSD: 16x16x64 = 16384 MACs per 16 cycles per core",
                      "gmacs": 1024 * cores * ghz, "gops": 2 * 1024 * cores * ghz}
    if measured:
        out["measured"] = {"vnni_gmacs": measured["vnni_gmacs_total"],
                           "amx_gmacs": measured.get("amx_gmacs_total"),
                           "vnni_macs_per_cycle_per_core": measured["vnni_macs_per_cycle_per_core"],
                           "source": "probe: " + comp["instruction"] + f", {cores} copies at once"}
    return out


def efficiency_table(rows: list[dict], breakdown: dict, machine: dict, probe: dict) -> dict:
    """Achieved int8 ops/s (2 x executed int8 MACs / p50) as fractions of the peaks."""
    out_rows = []
    gemm = probe.get("ort_int8_gemm") if isinstance(probe, dict) else None
    ncpu = machine["cpu"]["logical_cpus"]
    for r in rows:
        if r["precision"] != "int8":
            continue
        cores = min(r["threads"], ncpu)
        peaks = int8_peaks(machine, probe, cores)
        # OpenVINO fuses its own graph: count every QDQ node as int8 for it
        per_image = breakdown["int8_executed" if r["backend"] == "ort-int8" else "int8_qdq"]
        seconds = r["latency_ms"]["p50"] * 1e-3
        gmacs = per_image * r["batch"] / seconds / 1e9
        e = {"backend": r["backend"], "threads": r["threads"], "batch": r["batch"],
             "int8_macs_per_image": per_image, "achieved_gmacs": gmacs, "achieved_gops": 2 * gmacs,
             "all_macs_gops": 2 * breakdown["total"] * r["batch"] / seconds / 1e9, "peaks": peaks,
             "fraction_vnni_peak": gmacs / peaks["vnni"]["gmacs"] if peaks["vnni"] else None,
             "fraction_amx_peak": gmacs / peaks["amx"]["gmacs"] if peaks["amx"] else None,
             "fraction_vnni_measured": (gmacs / peaks["measured"]["vnni_gmacs"]
                                        if peaks["measured"] else None),
             "fraction_ort_gemm": (gmacs / gemm[str(r["threads"])]["gmacs"]
                                   if gemm and str(r["threads"]) in gemm else None)}
        out_rows.append(e)
    return {"rows": out_rows,
            "note": "int8 MACs: the Conv/MatMul/Gemm MACs ORT runs in integer kernels (OpenVINO: "
                    "every QDQ-wrapped node); the float remainder (pose head, unfused QDQ nodes, "
                    "attention glue) costs time but adds no int8 ops"}


CONTENDED = 0.10  # other processes' share of the CPUs above which a measurement is flagged


def contention(report: dict) -> dict:
    """The worst background CPU share seen by any measurement group, and whether to distrust."""
    loads = [r.get("background_cpu") for r in report["backends"] + report["e2e"]]
    sc = report.get("scaling") or {}
    loads += [r.get("background_cpu") for k in ("input_size", "order") for r in sc.get(k, [])]
    loads += [r.get("background_cpu") for r in (sc.get("nodes") or {}).get("rows", [])]
    loads = [x for x in loads if x]
    worst = max((x["other_processes"] for x in loads), default=None)
    steal = max((x["steal"] for x in loads), default=None)
    return {"max_other_processes": worst, "max_steal": steal, "threshold": CONTENDED,
            "contended": bool(worst is not None and (worst > CONTENDED or (steal or 0) > CONTENDED))}


def targets(report: dict) -> list[dict]:
    """The issue 7 targets at batch 1 and 2 threads (or the most threads measured)."""
    rows = report["backends"]
    threads = 2 if any(r["threads"] == 2 for r in rows) else max((r["threads"] for r in rows), default=1)
    get = {r["backend"]: r for r in rows if r["batch"] == 1 and r["threads"] == threads}
    out = []

    def add(name, value, target, better, value_p10=None):
        met = None if value is None else bool(value <= target if better == "<=" else value >= target)
        out.append({"target": name, "value": value, "goal": f"{better} {target}", "met": met,
                    "threads": threads, "batch": 1, "value_at_p10": value_p10})

    def p10_ratio(a, b):
        return a["latency_ms"]["p10"] / b["latency_ms"]["p10"] if a and b else None

    i8, tf, of = get.get("ort-int8"), get.get("torch-fp32"), get.get("ort-fp32")
    add("ort-int8 / torch-fp32 latency (paired p50)", i8 and tf and i8["ratio_vs_torch"],
        TARGETS["int8_vs_torch"], "<=", p10_ratio(i8, tf))
    add("ort-int8 / ort-fp32 latency (paired p50)", i8 and of and i8["ratio_vs_ort_fp32"],
        TARGETS["int8_vs_ort_fp32"], "<=", p10_ratio(i8, of))
    e2e = [e for e in report["e2e"]
           if e["backend"] == "ort-int8" and e["threads"] == threads and e["undistort"]]
    add("end-to-end FPS (ort-int8, undistortion, 1 box)", e2e[0]["fps"] if e2e else None,
        TARGETS["e2e_fps"], ">=", 1e3 / e2e[0]["frame_ms"]["p10"] if e2e else None)
    eff = [e for e in report["efficiency"]["rows"]
           if e["backend"] == "ort-int8" and e["threads"] == threads and e["batch"] == 1]
    frac = eff[0]["fraction_vnni_peak"] if eff else None
    add("ort-int8 int8 ops/s / VNNI peak", frac, TARGETS["vnni_fraction"], ">=",
        frac * i8["latency_ms"]["p50"] / i8["latency_ms"]["p10"] if frac and i8 else None)
    add("int8 file / fp32 file", report["model"]["file_ratio_int8_vs_fp32"],
        TARGETS["int8_file_ratio"], "<=")
    return out


# --- markdown -------------------------------------------------------------------------------


def _f(v, fmt="{:.2f}", none="–"):
    if v is None:
        return none
    try:
        return fmt.format(v)
    except (TypeError, ValueError):
        return str(v)


def _bg(row: dict) -> str:
    load = row.get("background_cpu")
    return _f(load and load["other_processes"], "{:.0%}")


def markdown(rep: dict) -> str:
    m, mach = rep["model"], rep["machine"]
    cpu, ver = mach["cpu"], mach["versions"]
    L = [f"# poselectr bench: {m['preset']}/{m['variant']}", ""]
    L.append(f"{cpu['model']}, {cpu['logical_cpus']} logical CPUs, flags {' '.join(cpu['flags'])}; "
             f"torch {ver.get('torch')}, onnxruntime {ver.get('onnxruntime')}, "
             f"openvino {ver.get('openvino') or 'not installed'}; load average "
             f"{', '.join(f'{x:.2f}' for x in mach['load_average'])} at the start.")
    cfg, macs = m["config"], m["macs_onnx"]
    cut = f" ({cfg['backbone_stages']} stages)" if cfg["backbone"].startswith("resnet") else ""
    L += ["", f"Model: {cfg['backbone']}{cut} at {cfg['input_size']}px, "
          f"{m['graph_nodes']} graph nodes, {m['parameters'] / 1e6:.2f} M parameters, "
          f"{m['macs'] / 1e9:.3f} GMACs (torch counter; ONNX Conv/MatMul/Gemm "
          f"{macs['total'] / 1e9:.3f} G, in ORT int8 kernels {macs['int8_executed'] / 1e9:.3f} G), "
          f"{m['objects']} objects. Calibration: {m['calibration']}.", ""]
    c = rep.get("contention") or {}
    if c.get("contended"):
        L += [f"**Contended run**: other processes used up to {c['max_other_processes']:.0%} of the "
              f"CPUs (steal {_f(c['max_steal'], '{:.0%}')}) while a measurement ran (column bg); "
              "multi-threaded numbers, torch's OpenMP above all, degrade far more than "
              "single-threaded ones. Rerun on a quiet machine before trusting absolute numbers "
              "or 2-thread ratios.", ""]
    L += ["## Backends", "",
          "| backend | thr | batch | p50 ms | p90 ms | p99 ms | min ms | img/s | x torch | x ort-fp32 "
          "| file MB | peak RSS MB | RSS model MB | ADD(-S) 0.1d | runs | bg |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(rep["backends"], key=lambda r: (r["batch"], r["threads"], BACKENDS.index(r["backend"]))):
        lat = r["latency_ms"]
        L.append(f"| {r['backend']} | {r['threads']} | {r['batch']} | {lat['p50']:.2f} | {lat['p90']:.2f} "
                 f"| {lat['p99']:.2f} | {lat['min']:.2f} | {r['throughput_ips']:.0f} "
                 f"| {_f(r['ratio_vs_torch'])} | {_f(r['ratio_vs_ort_fp32'])} | {r['file_bytes'] / 1e6:.2f} "
                 f"| {_f(r['rss_peak_mb'], '{:.0f}')} | {_f(r['rss_model_mb'], '{:.0f}')} "
                 f"| {_f(r.get('accuracy_add_s_0.1d'), '{:.1f}')} | {r['runs']} | {_bg(r)} |")
    L += ["", "x torch / x ort-fp32: paired latency ratio (median over the interleaved rounds of the "
          "round medians) against that backend at the same threads and batch; lower is faster. "
          "img/s: batch / mean latency. torch-fp32's file is the checkpoint. RSS model: peak RSS "
          "minus RSS after importing the backend's library. bg: share of the CPUs other "
          "processes used while this row's group was measured.", ""]
    if rep["e2e"]:
        L += ["## End to end (runtime pipeline, synthetic 640x480 frames, one box)", "",
              "| model | thr | undistort | FPS | frame p50 ms | frame p90 ms | preprocess ms "
              "| inference ms | postprocess ms | frames | bg |", "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for e in rep["e2e"]:
            s = e["stage_ms"] or {}
            L.append(f"| {e['backend']} | {e['threads']} | {'yes' if e['undistort'] else 'no'} "
                     f"| {e['fps']:.0f} | {e['frame_ms']['p50']:.2f} | {e['frame_ms']['p90']:.2f} "
                     f"| {_f(s.get('preprocess'), '{:.3f}')} | {_f(s.get('inference'), '{:.3f}')} "
                     f"| {_f(s.get('postprocess'), '{:.3f}')} | {e['frames']} | {_bg(e)} |")
        L += ["", "FPS: frames / summed frame time (1 / mean). Stages: the pipeline's own timings "
              "(preprocess includes undistortion, crop and normalization).", ""]
    eff = rep["efficiency"]["rows"]
    if eff:
        L += ["## int8 efficiency", ""]
        pk0 = eff[0]["peaks"]
        L.append(f"Clock {_f(pk0['clock_ghz'], '{:.2f}')} GHz ({pk0['clock_source']}).")
        seen = set()
        for e in eff:
            p = e["peaks"]
            if p["cores"] in seen:
                continue
            seen.add(p["cores"])
            parts = []
            if p["vnni"]:
                parts.append(f"VNNI {p['vnni']['gops']:.0f} GOPS ({p['vnni']['source']})")
            if p["amx"]:
                parts.append(f"AMX {p['amx']['gops']:.0f} GOPS ({p['amx']['source']})")
            if p["measured"]:
                mm = p["measured"]
                parts.append(f"measured VNNI {2 * mm['vnni_gmacs']:.0f} GOPS "
                             f"({mm['vnni_macs_per_cycle_per_core']:.0f} MACs/cycle/core)"
                             + (f", AMX {2 * mm['amx_gmacs']:.0f} GOPS" if mm.get("amx_gmacs") else ""))
            L.append(f"- peaks of {p['cores']} core(s): " + "; ".join(parts))
        gemm = rep["probe"].get("ort_int8_gemm") if isinstance(rep["probe"], dict) else None
        if gemm:
            L.append("- ORT int8 GEMM (MatMulInteger u8s8 1024^3, best run): " + ", ".join(
                f"{t} thr {2 * v['gmacs']:.0f} GOPS" for t, v in gemm.items()))
        L += ["", "| backend | thr | batch | int8 GOPS | of VNNI peak | of measured VNNI | of AMX peak "
              "| of ORT GEMM |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for e in eff:
            L.append(f"| {e['backend']} | {e['threads']} | {e['batch']} | {e['achieved_gops']:.0f} "
                     f"| {_f(e['fraction_vnni_peak'], '{:.0%}')} | {_f(e['fraction_vnni_measured'], '{:.0%}')} "
                     f"| {_f(e['fraction_amx_peak'], '{:.1%}')} | {_f(e['fraction_ort_gemm'], '{:.0%}')} |")
        L += ["", rep["efficiency"]["note"] + ".", ""]
    sc = rep["scaling"]
    if sc:
        L += [f"## Scaling ({sc['threads']} threads, batch 1, p50 ms, {sc['weights']} weights)", ""]
        for key, title in (("input_size", "input size"), ("order", "polynomial order K")):
            if not sc.get(key):
                continue
            L += [f"### vs {title}", "",
                  "| input | nodes N | K | GMACs | graph-block MAC share | torch-fp32 | ort-fp32 | ort-int8 "
                  "| int8 / torch | int8 / ort-fp32 | bg |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
            for r in sc[key]:
                L.append(f"| {r['input_size']} | {r['graph_nodes']} | {r['order']} | {r['macs'] / 1e9:.3f} "
                         f"| {r['graph_block_mac_share']:.1%} | {r['torch-fp32']:.2f} | {r['ort-fp32']:.2f} "
                         f"| {r['ort-int8']:.2f} | {_f(r['int8_vs_torch'])} | {_f(r['int8_vs_ort_fp32'])} "
                         f"| {_bg(r)} |")
            L.append("")
        nd = sc.get("nodes")
        if nd and nd["rows"]:
            L += [f"### vs graph nodes N (the graph block alone: {nd['layers']} layers, D={nd['dim']}, "
                  f"K={nd['order']})", "",
                  "| N | grid | propagation GMACs | projection GMACs | torch-fp32 ms | ort-fp32 ms "
                  "| share of model (ort) | share of model (MACs) | head Linear params | bg |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
            for r in nd["rows"]:
                L.append(f"| {r['graph_nodes']} | {r['grid']}x{r['grid']} | {r['propagation_macs'] / 1e9:.4f} "
                         f"| {r['projection_macs'] / 1e9:.4f} | {r['torch-fp32']:.3f} | {r['ort-fp32']:.3f} "
                         f"| {_f(r.get('share_ort-fp32'), '{:.0%}')} | {_f(r.get('share_macs'), '{:.0%}')} "
                         f"| {r['head_first_linear_params'] / 1e6:.1f} M | {_bg(r)} |")
            L += ["", f"Share of model: the block's time over the preset model's time with its own "
                  f"{nd['preset_nodes']}-node block swapped for this one (the rest of the model as "
                  f"timed at the preset). The dense (K+1)N x N propagation outgrows the block's "
                  f"(K+1)D x D projection from N = D = {nd['propagation_exceeds_projection_from_nodes']}; "
                  + (f"the block takes over half of the model's time from N = {nd['dominates_from_nodes']}."
                     if nd['dominates_from_nodes'] is not None else
                     "the block stays under half of the model's time over the measured range."), ""]
    tt = rep["targets"][0]["threads"] if rep["targets"] else 2
    preset = rep["model"]["preset"]
    scope = "" if preset == "edge" else f"; set for the edge preset, shown for this {preset} model"
    L += [f"## Targets (issue 7: batch 1, 2 threads; measured at {tt} threads{scope})", "",
          "| target | measured | goal | met | same from p10 latencies |", "|---|---:|---|---|---:|"]
    for t in rep["targets"]:
        met = "yes" if t["met"] else ("no" if t["met"] is not None else "–")
        L.append(f"| {t['target']} | {_f(t['value'], '{:.3f}')} | {t['goal']} | {met} "
                 f"| {_f(t.get('value_at_p10'), '{:.3f}')} |")
    L += ["", "The last column recomputes each latency-based target from the 10th-percentile "
          "latencies, which background load disturbs least; the file ratio has no such column.", ""]
    if rep["skipped"]:
        L += ["## Skipped", ""] + [f"- {s['what']}: {s['reason']}" for s in rep["skipped"]] + [""]
    L.append(f"Measured in one run of {rep.get('seconds', 0):.0f} s; compare ratios within a run, "
             "not absolute times across runs.")
    return "\n".join(L) + "\n"


def _json_default(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")


# ================================================================================================
# Inside a measurement process: set one thing up, then time it on request.
# Imports only what that one backend needs.
# ================================================================================================


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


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


def ov_config(threads: int, precision: str = "f32") -> dict:
    """OpenVINO CPU settings for one stream of low-latency inference on `threads` threads."""
    return {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
            # fp32 means fp32: OpenVINO would otherwise pick bf16 on AMX / AVX512_BF16 CPUs
            "INFERENCE_PRECISION_HINT": precision}


def _inputs(batch: int, size: int):
    import numpy as np

    x = np.random.default_rng(0).standard_normal((batch, 3, size, size)).astype(np.float32)
    return x, np.zeros(batch, np.int64)


def _setup_torch(spec: dict):
    import torch

    info = {"rss_after_import_mb": _status_mb("VmRSS"), "versions": {"torch": torch.__version__}}
    torch.set_num_threads(spec["threads"])
    t0 = time.perf_counter()
    if spec.get("checkpoint"):
        from poselectr.checkpoint import model_from_checkpoint

        model = model_from_checkpoint(spec["checkpoint"])[0]
    else:
        from poselectr.config import ModelConfig
        from poselectr.models import build_model

        torch.manual_seed(0)
        model = build_model(ModelConfig(**spec["model_config"])).eval()
    info["load_s"] = time.perf_counter() - t0
    x, idx = _inputs(spec["batch"], spec["input_size"])
    xt, it = torch.from_numpy(x), torch.from_numpy(idx)

    def fn():
        with torch.inference_mode():
            model(xt, it)

    return fn, info, None


def _ort_session(path: str, threads: int, options: dict | None):
    """The runtime's PoseSession, or (with `options`) a raw session from the runtime's session
    options plus ``options["config"]`` entries; returns (run(images, idx), info)."""
    import onnxruntime as ort

    from runtime.session import PoseSession

    if not options:
        sess = PoseSession(path, threads=threads)
        return sess.infer, {"precision": sess.metadata.precision}
    so = PoseSession._options(threads, options.get("optimization", "all"), options.get("spinning", False))
    for k, v in (options.get("config") or {}).items():
        so.add_session_config_entry(k, str(v))
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    return (lambda images, idx: sess.run(None, {names[0]: images, names[1]: idx})), {}


def _setup_ort(spec: dict):
    import onnxruntime as ort

    info = {"rss_after_import_mb": _status_mb("VmRSS"), "versions": {"onnxruntime": ort.__version__}}
    t0 = time.perf_counter()
    infer, extra = _ort_session(spec["path"], spec["threads"], spec.get("options"))
    info.update(extra, load_s=time.perf_counter() - t0)
    x, idx = _inputs(spec["batch"], spec["input_size"])
    return (lambda: infer(x, idx)), info, None


def _setup_openvino(spec: dict):
    import openvino as ov

    from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT

    info = {"rss_after_import_mb": _status_mb("VmRSS"), "versions": {"openvino": ov.get_version()}}
    B, S = spec["batch"], spec["input_size"]
    t0 = time.perf_counter()
    core = ov.Core()
    model = core.read_model(spec["path"])
    model.reshape({INPUT_IMAGE: [B, 3, S, S], INPUT_OBJECT: [B]})
    compiled = core.compile_model(model, "CPU", ov_config(spec["threads"], spec.get("precision", "f32")))
    req = compiled.create_infer_request()
    info["load_s"] = time.perf_counter() - t0
    info["precision"] = str(compiled.get_property("INFERENCE_PRECISION_HINT"))
    x, idx = _inputs(B, S)
    feed = {INPUT_IMAGE: x, INPUT_OBJECT: idx}
    return (lambda: req.infer(feed)), info, None


def _setup_pipeline(spec: dict):
    """The runtime pipeline on synthetic 640x480 frames, one box, optionally undistorting."""
    import cv2
    import numpy as np

    from runtime.intrinsics import CameraIntrinsics
    from runtime.pipeline import STAGES, PosePipeline
    from runtime.session import PoseSession

    info = {"rss_after_import_mb": _status_mb("VmRSS")}
    sess = PoseSession(spec["path"], threads=spec["threads"])
    W, H = 640, 480
    K = np.array([[600.0, 0, W / 2], [0, 600.0, H / 2], [0, 0, 1]])
    cam = CameraIntrinsics(K, np.array([-0.12, 0.05, 0.001, -0.001, 0.0]), W, H)
    pipe = PosePipeline(sess, intrinsics=cam, undistort=spec["undistort"])
    rng = np.random.default_rng(0)
    frames = [cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 3.0)
              for _ in range(8)]
    boxes = [(sess.metadata.objects[0].obj_id, (240.0, 160.0, 160.0, 150.0))]
    info["frame"] = f"{W}x{H} BGR uint8, one 160x150 box, {'undistorted' if spec['undistort'] else 'rectified'}"
    state = {"i": 0, "timed": []}

    def warm():
        pipe.process(frames[state["i"] % len(frames)], boxes)
        state["i"] += 1

    def fn():
        warm()
        state["timed"].append(pipe.last_timings)

    def final():
        t = state["timed"]
        return {"stage_ms": {s: sum(getattr(x, s) for x in t) / max(len(t), 1) for s in STAGES}}

    return fn, info, (final, warm)


def _setup_gemm(spec: dict):
    """ORT's int8 GEMM (MatMulInteger u8 x s8 -> s32) on an n^3 product."""
    import numpy as np
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    n = spec["size"]
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.integers(-100, 100, (n, n)).astype(np.int8), "B")
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["A", "B"], ["Y"])], "gemm",
        [helper.make_tensor_value_info("A", TensorProto.UINT8, [n, n])],
        [helper.make_tensor_value_info("Y", TensorProto.INT32, [n, n])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = spec["threads"]
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    a = rng.integers(0, 255, (n, n)).astype(np.uint8)
    return (lambda: sess.run(None, {"A": a})), {}, None


def _setup_block_ort(spec: dict):
    import numpy as np
    import onnxruntime as ort

    from runtime.session import PoseSession

    x = np.random.default_rng(0).standard_normal((1, spec["nodes"], spec["dim"])).astype(np.float32)
    so = PoseSession._options(spec["threads"], "all", False)  # the runtime's session options
    sess = ort.InferenceSession(spec["path"], so, providers=["CPUExecutionProvider"])
    return (lambda: sess.run(None, {"x": x})), {}, None


def _setup_block_torch(spec: dict):
    import numpy as np
    import torch

    from poselectr.layers import PolynomialGraphConv

    torch.set_num_threads(spec["threads"])
    side = int(round(spec["nodes"] ** 0.5))
    torch.manual_seed(0)
    block = torch.nn.Sequential(*[
        PolynomialGraphConv(dim=spec["dim"], grid=(side, side), order=spec["order"], basis=spec["basis"])
        for _ in range(spec["layers"])]).eval()
    x = torch.from_numpy(np.random.default_rng(0).standard_normal((1, spec["nodes"], spec["dim"]))
                         .astype(np.float32))

    def fn():
        with torch.inference_mode():
            block(x)

    return fn, {}, None


SETUPS = {"torch": _setup_torch, "ort": _setup_ort, "openvino": _setup_openvino,
          "pipeline": _setup_pipeline, "gemm": _setup_gemm, "block-ort": _setup_block_ort,
          "block-torch": _setup_block_torch}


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
