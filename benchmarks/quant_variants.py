"""int8 quantization and ONNX Runtime session variants, measured against the shipped int8 model.

    python -m benchmarks.quant_variants --fp32 OUT/model.onnx [--out DIR] [--threads 2]
        [--runs 200] [--rounds 10] [--calib DIR] [--only NAME,...] [--no-session]
        [--extra NAME=M.int8.onnx,...] [--data BOP_ROOT] [--calib-method mse|minmax]

Each variant re-quantizes the fp32 model with ORT's `quantize_static` (the same QDQ recipe as
export/quantize.py, with one option changed) or runs the shipped int8 model with other session
options. Per variant: file size; latency at batch 1 in its own process, interleaved with all the
others (`poselectr bench`'s machinery), as a paired ratio against the shipped int8 model and
ORT fp32; output drift against fp32 on held-out random crops (SQNR of the 12 outputs, centred
over the crops: with random weights this is the only accuracy proxy there is; redo on a
trained checkpoint with ADD(-S)); what is left of QDQ in ORT's optimized graph and the
profiler's int8 / Q-DQ / float kernel-time split. These are experiments for the export owner:
nothing here changes export/quantize.py. `--extra` measures other int8 files of the same model
beside them (e.g. one exported with `poselectr export --sparsemax sort`). `--calib-method` is the
activation ranges every variant starts from: the method the model's shipped file was exported
with (mse, the export default; the shipped LM-O file is minmax), so "shipped" rebuilds it.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

# ops with QDQ-aware kernels or pass-through handling in ORT, for the "more ops" variant
MORE_OPS = ["Add", "MaxPool", "Concat", "Transpose", "Reshape", "Squeeze", "Unsqueeze",
            "Gather", "Split"]


def graph_nodes(fp32: Path) -> dict[str, list[str]]:
    """Node-name groups of the exported fp32 graph the variants include or exclude."""
    import onnx

    from export.quantize import is_depthwise

    g = onnx.load(str(fp32)).graph
    inits = {i.name for i in g.initializer}
    mm = [n for n in g.node if n.op_type == "MatMul"]
    return {
        "head": [n.name for n in g.node if n.op_type in ("Gemm", "MatMul") and "/head/" in n.name],
        "head_out": [n.name for n in g.node if n.op_type in ("Gemm", "MatMul") and "/head/out" in n.name],
        "legendre": [n.name for n in mm if n.name.startswith("/graph.")],
        "legendre_weights": [n.input[0] for n in mm if n.name.startswith("/graph.") and n.input[0] in inits],
        # activation x activation products: Q K^T and attention x V
        "attention_act": [n.name for n in mm if "/stages." in n.name
                          and not ({n.input[0], n.input[1]} & inits)],
        "depthwise_weights": [n.input[1] for n in g.node if is_depthwise(n) and n.input[1] in inits],
        "depthwise": [n.name for n in g.node if is_depthwise(n)],
    }


def quantize_variant(fp32: Path, out: Path, images, obj_index, *,
                     op_types: tuple[str, ...] | list[str] | None = None,
                     exclude: list[str] | None = None, per_channel: bool = True,
                     extra: dict | None = None, activation: str = "QUInt8", weights: str = "portable",
                     reduce_range: bool = False, rounding: str = "sequential", float_adds: bool = True,
                     float_boundaries: bool = True, method: str = "mse") -> Path:
    """export/quantize.py's recipe (QDQ, MSE ranges, u8 activations, portable per-channel weights,
    its default float nodes) with the given options changed: `quantize_int8` with those options."""
    from export.quantize import quantize_int8

    quantize_int8(fp32, out, images, obj_index, method, exclude=exclude, per_channel=per_channel,
                  activation_type=activation, op_types=op_types, extra_options=extra, weights=weights,
                  reduce_range=reduce_range, rounding=rounding, float_adds=float_adds,
                  float_boundaries=float_boundaries)
    return out


def export_report_method(int8: Path) -> str | None:
    """The activation-range method in the export report beside an int8 file (`X.int8.onnx` ->
    `X.export.json`, as `poselectr export` writes it), or None where there is none."""
    report = Path(int8).with_name(Path(int8).name.removesuffix(".int8.onnx") + ".export.json")
    try:
        return json.loads(report.read_text())["int8"]["method"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def variants(fp32: Path, method: str = "mse") -> dict[str, dict]:
    """name -> {"doc": what changed, "kwargs": quantize_variant options} (None: the shipped one).

    Every variant starts from export/quantize.py's own defaults (its float nodes:
    `default_float_nodes`) with the activation ranges of `method`, and changes one thing.
    """
    from onnxruntime.quantization import QuantType

    from export.quantize import OP_TYPES_TO_QUANTIZE, QUANTIZED_OPS, default_float_nodes

    g = graph_nodes(fp32)
    shipped_float = default_float_nodes(fp32)
    ops = list(OP_TYPES_TO_QUANTIZE)  # the shipped op types: Conv/MatMul/Gemm and Relu
    per_tensor_legendre = {w: [{"quant_type": QuantType.QInt8, "symmetric": True}]
                           for w in g["legendre_weights"]}
    other_ranges_doc = ("each activation's whole calibration range (--calib-method minmax; the edge "
                        "export of Dec 21, evening)" if method == "mse" else
                        "MSE activation ranges (--calib-method mse, the export default)")
    table = {
        "shipped": {"doc": f"export/quantize.py as it is, {method} ranges (float: "
                           + (", ".join(shipped_float) or "none") + ")", "kwargs": None},
        "no-relu": {"doc": "Conv/MatMul/Gemm only (the default before Relu was added): each Relu "
                           "runs between a DQ and a Q instead of folding into its conv's scale",
                    "kwargs": {"op_types": list(QUANTIZED_OPS)}},
        "legendre-float": {"doc": "the Legendre propagation MatMuls left float (ORT does not fuse "
                                  "them: per-channel along the reduction axis)",
                           "kwargs": {"exclude": shipped_float + g["legendre"]}},
        "legendre-per-tensor": {"doc": "the Legendre basis quantized per tensor so the MatMul "
                                       "can fuse to QLinearMatMul",
                                "kwargs": {"extra": {"TensorQuantOverrides": per_tensor_legendre}}},
        "head-float": {"doc": "the whole pose head float (export/quantize.py's default before "
                              "8618adb)", "kwargs": {"exclude": sorted(set(shipped_float + g["head"]))}},
        "head-int8": {"doc": "the head's output Gemm int8 too (nothing float)",
                      "kwargs": {"exclude": []}},
        "attn-float": {"doc": "attention's activation x activation MatMuls float",
                       "kwargs": {"exclude": shipped_float + g["attention_act"]}},
        "per-tensor": {"doc": "per-tensor weights everywhere", "kwargs": {"per_channel": False}},
        "s8-weights": {"doc": "int8 weights everywhere (--int8-weights s8; saturates on AVX2-only "
                              "x86-64)", "kwargs": {"weights": "s8"}},
        "s8-reduce-range": {"doc": "int8 weights in 7 bits (--int8-weights s8 --reduce-range)",
                            "kwargs": {"weights": "s8", "reduce_range": True}},
        "uint8-all": {"doc": "uint8 weights on the depthwise convs too",
                      "kwargs": {"extra": {"TensorQuantOverrides": {
                          w: [{"axis": 0, "quant_type": QuantType.QUInt8}] for w in g["depthwise_weights"]}}}},
        "depthwise-float": {"doc": "the depthwise convs left float (the first layers an "
                                   "accuracy-aware export by drift gives back)",
                            "kwargs": {"exclude": shipped_float + g["depthwise"]}},
        "gptq-rounding": {"doc": "each conv rounded by GPTQ against fp32's inputs, no bias "
                                 "correction (--int8-rounding gptq; the export of Dec 21, "
                                 "afternoon)", "kwargs": {"rounding": "gptq"}},
        "other-ranges": {"doc": other_ranges_doc, "kwargs": {"method": "minmax" if method == "mse" else "mse"}},
        "nearest-rounding": {"doc": "each weight rounded to its nearest grid point (--int8-rounding "
                                    "nearest)", "kwargs": {"rounding": "nearest"}},
        "fused-adds": {"doc": "residual adds left to ONNX Runtime's QLinearAdd (--int8-adds fused)",
                       "kwargs": {"float_adds": False}},
        "quantized-boundaries": {"doc": "the image input and the Gemm/MatMul outputs only float ops "
                                        "read quantized too (--int8-boundaries quantized; the export "
                                        "of Dec 21, morning)", "kwargs": {"float_boundaries": False}},
        "dec20-recipe": {"doc": "nearest rounding, fused adds, quantized boundaries: the recipe of "
                                "docs/BENCHMARKS.md's tables",
                         "kwargs": {"rounding": "nearest", "float_adds": False, "float_boundaries": False}},
        "more-ops": {"doc": "Add/MaxPool/Concat/shape ops quantized too (fewer float islands, "
                            "more QDQ fusion)", "kwargs": {"op_types": ops + MORE_OPS}},
    }
    for v in table.values():
        if v["kwargs"] is not None:
            v["kwargs"] = {"method": method, **v["kwargs"]}
    return table


SESSION_VARIANTS = {
    "runtime default": {"doc": "PoseSession: opt all, spinning off", "options": None},
    "raw session": {"doc": "the same options through InferenceSession.run (no PoseSession checks)",
                    "options": {}},
    "spinning on": {"doc": "session.intra_op.allow_spinning=1", "options": {"spinning": True}},
    "opt extended": {"doc": "graph optimization level extended (no NCHWc/NHWC layout passes)",
                     "options": {"optimization": "extended"}},
    "opt basic": {"doc": "graph optimization level basic", "options": {"optimization": "basic"}},
    "no QDQ fusion": {"doc": "session.disable_quant_qdq=1 (DQ -> float op -> Q everywhere)",
                      "options": {"config": {"session.disable_quant_qdq": "1"}}},
    "QDQ cleanup": {"doc": "session.enable_quant_qdq_cleanup=1",
                    "options": {"config": {"session.enable_quant_qdq_cleanup": "1"}}},
    "dynamic block base 4": {"doc": "session.dynamic_block_base=4 (finer work split)",
                             "options": {"config": {"session.dynamic_block_base": "4"}}},
    "gelu approximation": {"doc": "optimization.enable_gelu_approximation=1",
                           "options": {"config": {"optimization.enable_gelu_approximation": "1"}}},
    "x64quantprecision": {"doc": "session.x64quantprecision=1",
                          "options": {"config": {"session.x64quantprecision": "1"}}},
}


def outputs(path: Path, images, idx):
    from runtime.session import PoseSession

    return PoseSession(path, threads=1).infer(images, idx)


def sqnr_db(ref, got) -> float:
    import numpy as np

    signal = ref - ref.mean(axis=0, keepdims=True)
    noise = got - ref
    return float(10 * np.log10((signal ** 2).sum() / max((noise ** 2).sum(), 1e-30)))


def add_scorer(a, meta):
    """path -> mean ADD(-S) 0.1d [%] of that ONNX model on --data (the runtime session)."""
    from types import SimpleNamespace

    from bench.inputs import held_out_batches
    from poselectr.config import ModelConfig
    from poselectr.evaluate import predict, score
    from runtime.session import PoseSession

    cfg = SimpleNamespace(model=ModelConfig(**meta.model_config))
    batches, points = held_out_batches(a.data, cfg, meta, a.split, a.data_limit or None)

    def scorer(path: Path) -> float:
        records = predict(PoseSession(path, threads=a.threads).infer, batches(), meta.translation,
                          meta.rotation, meta.objects)
        return score(records, list(meta.objects), points)["mean"]["add_or_adds"]

    return scorer


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    from bench.inputs import held_out_batches, random_crops
    from bench.stats import latency_stats, paired_ratio
    from bench.workers import Worker, interleave
    from benchmarks import profile_int8
    from runtime.model_file import read_metadata

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fp32", required=True, type=Path, help="fp32 model from `poselectr bench`/export")
    p.add_argument("--int8", type=Path, help="the shipped int8 model (default: quantized here as shipped)")
    p.add_argument("--out", type=Path, default=Path("bench-variants"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--max-seconds", type=float, default=6.0)
    p.add_argument("--calib", help="calibration set folder (default: 64 random crops as bench uses)")
    p.add_argument("--calib-data", help="BOP root: calibrate every variant on --calib-count crops of "
                   "its --calib-split (what `poselectr export` does with a dataset)")
    p.add_argument("--calib-split", default="train")
    p.add_argument("--calib-count", type=int, default=256)
    p.add_argument("--calib-method", default="mse", choices=("mse", "minmax"),
                   help="the activation ranges every variant starts from: the shipped file's "
                        "(mse: the export default; minmax: the shipped LM-O file)")
    p.add_argument("--only", help="comma-separated quantization variant names")
    p.add_argument("--extra", default="", help="NAME=PATH,...: int8 files of the same model "
                   "measured beside the variants (as they are, not re-quantized)")
    p.add_argument("--no-session", action="store_true", help="skip the session-option variants")
    p.add_argument("--no-profile", action="store_true", help="skip the per-variant ORT profile")
    p.add_argument("--data", help="BOP root: also score ADD(-S) 0.1d per variant (trained models)")
    p.add_argument("--split", default="test")
    p.add_argument("--data-limit", type=int, default=300)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    meta = read_metadata(a.fp32)
    if meta.crop_geometry:
        p.error(f"{a.fp32} reads the crop geometry (--crop-geometry); these variants feed crops alone")
    if a.calib:
        from export.calib_set import load_calibration_set

        cs = load_calibration_set(a.calib, meta.input_size)
        images, idx = np.asarray(cs.images, np.float32), np.asarray(cs.obj_index, np.int64)
    elif a.calib_data:
        from types import SimpleNamespace

        from poselectr.config import ModelConfig

        cfg = SimpleNamespace(model=ModelConfig(**meta.model_config))
        batches, _ = held_out_batches(a.calib_data, cfg, meta, a.calib_split, a.calib_count)
        got = list(batches())
        images = np.concatenate([np.asarray(b["image"], np.float32) for b in got])
        idx = np.concatenate([np.asarray(b["obj_index"], np.int64) for b in got])
    else:
        images = random_crops(meta, 64, seed=1)
        idx = np.arange(len(images), dtype=np.int64) % len(meta.objects)
    held = random_crops(meta, 64, seed=3)
    held_idx = np.arange(len(held), dtype=np.int64) % len(meta.objects)
    ref = outputs(a.fp32, held, held_idx)
    scorer = add_scorer(a, meta) if a.data else None
    fp32_accuracy = scorer(a.fp32) if scorer else None

    from export.quantize import quantize_int8

    shipped_method = export_report_method(a.int8) if a.int8 else None
    if shipped_method not in (None, a.calib_method):
        p.error(f"{a.int8} was exported with --calib-method {shipped_method} (its export report says "
                f"so): pass --calib-method {shipped_method}, or every variant differs from it twice")
    table = variants(a.fp32, a.calib_method)
    if a.only:
        keep = set(a.only.split(",")) | {"shipped"}
        table = {k: v for k, v in table.items() if k in keep}
    for item in filter(None, a.extra.split(",")):
        name, _, given = item.partition("=")
        if not given or not Path(given).is_file():
            p.error(f"--extra {item!r}: give NAME=PATH of an existing int8 ONNX file")
        table[name] = {"doc": f"given file {given}", "kwargs": None, "file": Path(given)}
    files: dict[str, Path] = {}
    results: dict[str, dict] = {}
    for name, v in table.items():
        path = a.out / (re.sub(r"[^a-z0-9]+", "-", name) + ".int8.onnx")
        try:
            if v.get("file"):
                path = v["file"]
            elif v["kwargs"] is None:
                if a.int8:
                    path = a.int8
                else:
                    quantize_int8(a.fp32, path, images, idx, a.calib_method)
            else:
                quantize_variant(a.fp32, path, images, idx, **v["kwargs"])
        except Exception as e:  # noqa: BLE001 - a variant ORT refuses is a result too
            results[name] = {"doc": v["doc"], "error": f"{type(e).__name__}: {str(e)[:300]}"}
            continue
        files[name] = path
        got = outputs(path, held, held_idx)
        r = {"doc": v["doc"], "path": str(path), "bytes": path.stat().st_size,
             "sqnr_db": sqnr_db(ref, got), "max_abs_diff": float(np.abs(got - ref).max())}
        if scorer:
            r["add_s"] = scorer(path)
            r["add_s_change"] = r["add_s"] - fp32_accuracy
        if not a.no_profile:
            prof = profile_int8.profile(str(path), a.threads, 100, 1, "all", False, {})
            r.update({k: prof[k] for k in ("share_int8_kernels", "share_qdq", "share_float")})
            r["leftover_qdq"] = sum(q["count"] for q in prof["leftover_qdq"])
            r["optimized_ops"] = prof["optimized_op_counts"]
        results[name] = r

    S = meta.input_size
    workers = [Worker("ort-fp32", {"setup": "ort", "path": str(a.fp32), "threads": a.threads,
                                   "batch": 1, "input_size": S}, a.out / "logs")]
    for name, path in files.items():
        workers.append(Worker(name, {"setup": "ort", "path": str(path), "threads": a.threads,
                                     "batch": 1, "input_size": S}, a.out / "logs"))
    skipped: list[dict] = []
    done = {w.name: latency_stats(w.rounds)
            for w in interleave(workers, a.runs, a.rounds, 20, a.max_seconds, skipped)}
    base = done.get("shipped")
    for name, r in results.items():
        if name in done:
            r["p50_ms"] = done[name]["p50"]
            r["vs_shipped"] = paired_ratio(done[name], base) if base else None
            r["vs_ort_fp32"] = paired_ratio(done[name], done["ort-fp32"]) if "ort-fp32" in done else None
    session: dict[str, dict] = {}
    if not a.no_session and "shipped" in files:
        workers = [Worker(f"session-{name}", {"setup": "ort", "path": str(files["shipped"]),
                                              "threads": a.threads, "batch": 1, "input_size": S,
                                              "options": v["options"]}, a.out / "logs")
                   for name, v in SESSION_VARIANTS.items()]
        sdone = {w.name[len("session-"):]: latency_stats(w.rounds)
                 for w in interleave(workers, a.runs, a.rounds, 20, a.max_seconds, skipped)}
        sbase = sdone.get("runtime default")
        for name, v in SESSION_VARIANTS.items():
            session[name] = {"doc": v["doc"], **({"p50_ms": sdone[name]["p50"],
                                                  "vs_default": paired_ratio(sdone[name], sbase)}
                                                 if name in sdone and sbase else {"error": "failed"})}
    report = {"fp32": str(a.fp32), "fp32_add_s": fp32_accuracy, "threads": a.threads, "batch": 1,
              "runs": a.runs,
              "rounds": a.rounds, "fp32_bytes": a.fp32.stat().st_size,
              "ort_fp32_p50_ms": done.get("ort-fp32", {}).get("p50"),
              "quantization": results, "session": session, "skipped": skipped}
    (a.out / "variants.json").write_text(json.dumps(report, indent=1))
    md = markdown(report)
    (a.out / "variants.md").write_text(md)
    print(md)
    return 0


def markdown(r: dict) -> str:
    def f(v, fmt="{:.2f}"):
        return "–" if v is None else fmt.format(v)

    acc = r.get("fp32_add_s") is not None
    L = [f"### int8 variants ({r['threads']} threads, batch 1, {r['runs']} runs in {r['rounds']} "
         f"interleaved rounds; ORT fp32 p50 {f(r['ort_fp32_p50_ms'])} ms"
         + (f", fp32 ADD(-S) 0.1d {r['fp32_add_s']:.1f}%)" if acc else ")"), "",
         "| variant | p50 ms | x shipped | x ort-fp32 | file / fp32 | output SQNR dB "
         + ("| ADD(-S) change pts " if acc else "") + "| leftover Q/DQ "
         "| int8 / QDQ / float kernel time | what changed |",
         "|---|---:|---:|---:|---:|---:|" + ("---:|" if acc else "") + "---:|---|---|"]
    for name, v in r["quantization"].items():
        if "error" in v:
            L.append(f"| {name} | – | – | – | – | – | " + ("– | " if acc else "")
                     + f"– | – | {v['doc']}; failed: {v['error']} |")
            continue
        split = (f"{v['share_int8_kernels']:.0%} / {v['share_qdq']:.0%} / {v['share_float']:.0%}"
                 if "share_qdq" in v else "–")
        L.append(f"| {name} | {f(v.get('p50_ms'))} | {f(v.get('vs_shipped'))} | {f(v.get('vs_ort_fp32'))} "
                 f"| {v['bytes'] / r['fp32_bytes']:.3f} | {v['sqnr_db']:.1f} "
                 + (f"| {f(v.get('add_s_change'), '{:+.1f}')} " if acc else "")
                 + f"| {v.get('leftover_qdq', '–')} | {split} | {v['doc']} |")
    if r["session"]:
        L += ["", "### session options on the shipped int8 model", "",
              "| option | p50 ms | x runtime default | what |", "|---|---:|---:|---|"]
        for name, v in r["session"].items():
            L.append(f"| {name} | {f(v.get('p50_ms'))} | {f(v.get('vs_default'))} | {v['doc']} |")
    if r["skipped"]:
        L += [""] + [f"- skipped {s['what']}: {s['reason']}" for s in r["skipped"]]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
