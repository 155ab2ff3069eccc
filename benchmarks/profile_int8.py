"""Where the time of an exported model goes in ONNX Runtime: per-op-type and per-node kernel time.

    python -m benchmarks.profile_int8 MODEL.onnx [--threads 2] [--runs 200] [--batch 1]
        [--opt all|extended|basic|disable] [--spinning] [--config KEY=VALUE ...] [--json OUT]

Runs in this one process (onnxruntime + onnx + numpy only), with the runtime's session options
(runtime.session.PoseSession._options) plus any ``--config`` session entries, and ORT's
profiler on. Prints:

* the optimized graph ORT actually runs: op counts, and what is left of QDQ: QuantizeLinear /
  DequantizeLinear nodes that did not fuse, each with what produces and consumes it (a DQ -> Q
  pair between two int8 kernels is a requantization: two full passes over the tensor);
* kernel time per op type (share of the summed kernel time) and the int8 / float split;
* the slowest nodes.

The profiler's own overhead inflates short kernels, so read shares, not absolute times; for
latency use `poselectr bench`.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time
from pathlib import Path

INT8_OPS = {"QLinearConv", "QLinearMatMul", "QGemm", "MatMulInteger", "ConvInteger",
            "QLinearAdd", "QLinearMul", "QLinearAveragePool", "QLinearGlobalAveragePool",
            "QLinearConcat", "QLinearSigmoid", "QLinearLeakyRelu", "QLinearSoftmax",
            "DynamicQuantizeMatMul", "MatMulIntegerToFloat", "QAttention"}
QDQ_OPS = {"QuantizeLinear", "DequantizeLinear"}


def optimized_graph(path: str, options) -> onnx.ModelProto:  # noqa: F821
    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options.optimized_model_filepath = str(Path(tmp) / "opt.onnx")
        ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
        options.optimized_model_filepath = ""
        return onnx.load(str(Path(tmp) / "opt.onnx"))


def leftover_qdq(proto) -> list[tuple[str, str, str, int]]:
    """(node kind, producer op, consumer ops, count) for Q/DQ nodes ORT did not fuse away."""
    g = proto.graph
    inits = {i.name for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    consumers = collections.defaultdict(list)
    for n in g.node:
        for i in n.input:
            consumers[i].append(n.op_type)
    c = collections.Counter()
    for n in g.node:
        if n.op_type not in QDQ_OPS:
            continue
        src = n.input[0]
        p = "initializer" if src in inits else (producer[src].op_type if src in producer else "graph input")
        c[(n.op_type, p, ",".join(sorted(consumers[n.output[0]])) or "graph output")] += 1
    return [(k[0], k[1], k[2], v) for k, v in c.most_common()]


def profile(path: str, threads: int, runs: int, batch: int, opt: str, spinning: bool,
            config: dict[str, str]) -> dict:
    import numpy as np
    import onnxruntime as ort

    from runtime.session import PoseSession

    def options():
        so = PoseSession._options(threads, opt, spinning)
        for k, v in config.items():
            so.add_session_config_entry(k, v)
        return so

    proto = optimized_graph(path, options())
    so = options()
    so.enable_profiling = True
    tmp = tempfile.mkdtemp()
    so.profile_file_prefix = os.path.join(tmp, "ort")
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()
    S = inp[0].shape[2]
    rng = np.random.default_rng(0)
    feed = {inp[0].name: rng.standard_normal((batch, 3, S, S)).astype(np.float32),
            inp[1].name: np.zeros(batch, np.int64)}
    if len(inp) > 2:  # a model that reads the crop geometry: a box right of centre
        feed[inp[2].name] = np.tile(np.array([[0.2, -0.1, 0.25]], np.float32), (batch, 1))
    warm = 20
    t0 = time.perf_counter()
    for _ in range(warm + runs):
        sess.run(None, feed)
    wall = (time.perf_counter() - t0) / (warm + runs) * 1e3
    events = json.load(open(sess.end_profiling()))
    per_op = collections.defaultdict(float)
    count = collections.Counter()
    per_node = collections.defaultdict(float)
    node_op = {}
    runs_seen = [e for e in events if e.get("name") == "model_run"]
    skip_until = runs_seen[warm - 1]["ts"] + runs_seen[warm - 1]["dur"] if len(runs_seen) > warm else 0
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time") or e["ts"] < skip_until:
            continue
        op = e["args"]["op_name"]
        per_op[op] += e["dur"]
        count[op] += 1
        name = e["name"][: -len("_kernel_time")]
        per_node[name] += e["dur"]
        node_op[name] = op
    total = sum(per_op.values())
    n_runs = max(len(runs_seen) - warm, 1)
    model_run = float(np.median([e["dur"] for e in runs_seen[warm:]])) / 1e3 if len(runs_seen) > warm else None
    int8 = sum(v for k, v in per_op.items() if k in INT8_OPS)
    qdq = sum(v for k, v in per_op.items() if k in QDQ_OPS)
    return {
        "model": path, "threads": threads, "batch": batch, "runs": runs, "opt": opt,
        "spinning": spinning, "config": config,
        "wall_ms_per_run_with_profiler": wall, "model_run_ms_p50": model_run,
        "kernel_ms_per_run": total / n_runs / 1e3,
        "share_int8_kernels": int8 / total if total else 0.0,
        "share_qdq": qdq / total if total else 0.0,
        "share_float": 1 - (int8 + qdq) / total if total else 0.0,
        "ops": [{"op": k, "per_run": count[k] / n_runs, "us_per_run": v / n_runs,
                 "share": v / total} for k, v in sorted(per_op.items(), key=lambda kv: -kv[1])],
        "top_nodes": [{"node": k, "op": node_op[k], "us_per_run": v / n_runs, "share": v / total}
                      for k, v in sorted(per_node.items(), key=lambda kv: -kv[1])[:25]],
        "optimized_op_counts": dict(collections.Counter(n.op_type for n in proto.graph.node).most_common()),
        "leftover_qdq": [{"node": a, "from": b, "to": c, "count": d} for a, b, c, d in leftover_qdq(proto)],
    }


def markdown(r: dict, top: int = 12) -> str:
    L = [f"### {Path(r['model']).name}: {r['threads']} threads, batch {r['batch']}, opt {r['opt']}, "
         f"spinning {'on' if r['spinning'] else 'off'}" + (f", {r['config']}" if r["config"] else ""), "",
         f"model_run p50 {r['model_run_ms_p50']:.3f} ms under the profiler; kernel time: int8 kernels "
         f"{r['share_int8_kernels']:.0%}, Q/DQ {r['share_qdq']:.0%}, float {r['share_float']:.0%}.", "",
         "| op | per run | us/run | share |", "|---|---:|---:|---:|"]
    for o in r["ops"][:top]:
        L.append(f"| {o['op']} | {o['per_run']:.0f} | {o['us_per_run']:.0f} | {o['share']:.1%} |")
    rest = r["ops"][top:]
    if rest:
        L.append(f"| ({len(rest)} other op types) | | {sum(o['us_per_run'] for o in rest):.0f} "
                 f"| {sum(o['share'] for o in rest):.1%} |")
    L += ["", "Unfused Q/DQ nodes in ORT's optimized graph:", "", "| node | from | to | count |",
          "|---|---|---|---:|"]
    for q in r["leftover_qdq"]:
        L.append(f"| {q['node']} | {q['from']} | {q['to']} | {q['count']} |")
    L += ["", "Slowest nodes:", "", "| node | op | us/run | share |", "|---|---|---:|---:|"]
    for n in r["top_nodes"][:top]:
        L.append(f"| {n['node']} | {n['op']} | {n['us_per_run']:.0f} | {n['share']:.1%} |")
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--opt", default="all", choices=("disable", "basic", "extended", "all"))
    p.add_argument("--spinning", action="store_true")
    p.add_argument("--config", action="append", default=[], metavar="KEY=VALUE",
                   help="ORT session config entry, e.g. session.disable_quant_qdq=1")
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--json", help="write the full result here")
    a = p.parse_args(argv)
    config = dict(kv.split("=", 1) for kv in a.config)
    r = profile(a.model, a.threads, a.runs, a.batch, a.opt, a.spinning, config)
    print(markdown(r, a.top))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
