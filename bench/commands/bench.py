"""`poselectr bench`: the command line (HELP, add_arguments, run).

What the benchmark measures and how: the `bench` package docstring and benchmarks/README.md;
the run itself is `bench.runner.Bench`, imported only when the command runs, so that
`poselectr --help` stays fast.
"""

from __future__ import annotations

import argparse

from bench.backends import BACKENDS

HELP = "benchmark PyTorch / ONNX Runtime / OpenVINO fp32 and int8: latency, size, RSS, FPS, efficiency"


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
    p.add_argument("--calib", help="int8 calibration set folder (export.calib_set); default: "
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
    p.add_argument("--out", default="runs/bench", help="output folder (default ./runs/bench)")


def run(args: argparse.Namespace) -> int:
    from bench.runner import Bench
    from runtime.errors import PoselectrError

    for name in ("warmup", "calib_count", "e2e_frames", "scaling_runs", "data_limit"):
        if getattr(args, name) < 0:
            raise PoselectrError(f"--{name.replace('_', '-')} must be >= 0")
    if args.runs < 1 or args.rounds < 1:
        raise PoselectrError("--runs and --rounds must be at least 1")
    if args.max_seconds <= 0:
        raise PoselectrError("--max-seconds must be positive")
    report = Bench(args).run()
    print(report["markdown"])
    print(f"written: {report['paths']['json']}  {report['paths']['markdown']}")
    return 0
