"""MAC counts: the whole model (torch's counter), the graph block's closed form, and the
Conv/MatMul/Gemm MACs of a QDQ ONNX model split by whether ONNX Runtime executes them in int8
kernels; and the efficiency table built on them (achieved int8 ops/s against the peaks)."""

from __future__ import annotations

from pathlib import Path

from bench.machine import int8_peaks


def count_model_macs(model, input_size: int) -> int:
    from poselectr.model_cost import count_macs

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
