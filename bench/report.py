"""The report: its schema name, the speed targets and whether they are met, bench.md (the
tables in markdown) and the encoder bench.json is written with."""

from __future__ import annotations

from pathlib import Path

from bench.backends import BACKENDS

SCHEMA = "poselectr-bench-1"
TARGETS = {  # the deployment speed targets: edge preset, batch 1, 2 threads
    "int8_vs_torch": 0.20,
    "int8_vs_ort_fp32": 0.40,
    "e2e_fps": 400.0,  # frame to pose, one object, tracked (issue 15; it was 150)
    "vnni_fraction": 0.50,
    "int8_file_ratio": 0.30,
}


def targets(report: dict) -> list[dict]:
    """The speed targets at batch 1 and 2 threads (or the most threads measured)."""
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

    tf, of = get.get("torch-fp32"), get.get("ort-fp32")
    for backend in ("ort-int8", "openvino-int8"):  # each int8 backend measured: the best one counts
        i8 = get.get(backend)
        if backend != "ort-int8" and i8 is None:
            continue
        add(f"{backend} / torch-fp32 latency (paired p50)", i8 and tf and i8["ratio_vs_torch"],
            TARGETS["int8_vs_torch"], "<=", p10_ratio(i8, tf))
        add(f"{backend} / ort-fp32 latency (paired p50)", i8 and of and i8["ratio_vs_ort_fp32"],
            TARGETS["int8_vs_ort_fp32"], "<=", p10_ratio(i8, of))
        e2e = sorted((e for e in report["e2e"]
                      if e["backend"] == backend and e["threads"] == threads and e["undistort"]),
                     key=lambda e: not e.get("tracked"))  # the tracked row when there is one
        if e2e or backend == "ort-int8":
            label = "tracking, " if e2e and e2e[0].get("tracked") else ""
            add(f"end-to-end FPS ({backend}, undistortion, {label}1 object)", e2e[0]["fps"] if e2e else None,
                TARGETS["e2e_fps"], ">=", 1e3 / e2e[0]["frame_ms"]["p10"] if e2e else None)
        eff = [e for e in report["efficiency"]["rows"]
               if e["backend"] == backend and e["threads"] == threads and e["batch"] == 1]
        frac = eff[0]["fraction_vnni_peak"] if eff else None
        add(f"{backend} int8 ops/s / VNNI peak", frac, TARGETS["vnni_fraction"], ">=",
            frac * i8["latency_ms"]["p50"] / i8["latency_ms"]["p10"] if frac and i8 else None)
    # the end-to-end goal is frame rate on the best backend, int8 or not: bf16 counts where it ran
    bf16 = [e for e in report["e2e"] if e["backend"] == "openvino-bf16" and e["threads"] == threads
            and e["undistort"] and e.get("tracked")]
    if bf16:
        add("end-to-end FPS (openvino-bf16, undistortion, tracking, 1 object)", bf16[0]["fps"],
            TARGETS["e2e_fps"], ">=", 1e3 / bf16[0]["frame_ms"]["p10"])
    add("int8 file / fp32 file", report["model"]["file_ratio_int8_vs_fp32"],
        TARGETS["int8_file_ratio"], "<=")
    return out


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
              "| model | thr | undistort | tracked | FPS | frame p50 ms | frame p90 ms | preprocess ms "
              "| inference ms | postprocess ms | frames | bg |",
              "|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for e in rep["e2e"]:
            s = e["stage_ms"] or {}
            L.append(f"| {e['backend']} | {e['threads']} | {'yes' if e['undistort'] else 'no'} "
                     f"| {'yes' if e.get('tracked') else 'no'} "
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
    L += [f"## Targets (batch 1, 2 threads; measured at {tt} threads{scope})", "",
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
