"""`Bench`: one benchmark run. It exports and quantizes the models (or checks the given ones),
starts and interleaves the measurement processes of each table (backends, end to end, the GEMM
probe, scaling), scores accuracy with `--data`, and writes bench.json and bench.md."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from bench.backends import available_backends, backend_spec, make_predictor, model_file, unavailable_reason
from bench.inputs import held_out_batches, metadata_from_checkpoint, random_crops
from bench.machine import compiled_peak_probe, machine_info
from bench.macs import count_model_macs, efficiency_table, graph_block_macs, mac_breakdown
from bench.report import SCHEMA, _json_default, markdown, targets
from bench.stats import contention, latency_stats, paired_ratio
from bench.workers import Worker, interleave
from runtime.geometry import plausible_crop_geometry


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
        e2e = self.end_to_end(files, backends) if a.e2e_frames else []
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
        from runtime.errors import PoselectrError
        from runtime.metadata import same_depth_correction
        from runtime.model_file import read_metadata

        a = self.args
        self.calibration_source = "given int8 model" if a.int8 else None
        fp32 = Path(a.onnx) if a.onnx else self.out / "model.onnx"
        if not a.onnx:
            from export.onnx_export import export_onnx

            export_onnx(self.model, self.meta, fp32)
        int8 = Path(a.int8) if a.int8 else self.out / "model.int8.onnx"
        if not a.int8:
            from export.quantize import quantize_int8

            images, index, geometry, source = self.calibration_crops()
            quantize_int8(fp32, int8, images, index, method="minmax", geometry=geometry)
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
            if not same_depth_correction(meta.objects, self.meta.objects):
                raise PoselectrError(f"{p} carries another depth correction or box refinement than the checkpoint "
                                     f"{a.checkpoint} (`poselectr fit-depth`); give models exported from it")
        return {"checkpoint": Path(a.checkpoint), "fp32": fp32, "int8": int8}

    def calibration_crops(self):
        """(images (N,3,S,S) float32, obj_index (N,) int64, geometry (N,3) float32 or None (for
        a model that reads the crop geometry), description)."""
        import numpy as np

        from runtime.geometry import crop_geometry

        a = self.args
        S = self.meta.input_size
        n = max(a.calib_count, 1)
        takes = self.meta.crop_geometry
        if a.calib:
            from export.calib_set import load_calibration_set
            from runtime.errors import PoselectrError

            if takes:
                raise PoselectrError(f"--calib {a.calib}: this model reads each crop's place in the frame, "
                                     "which a calibration set folder does not store; give --data ROOT instead")

            cs = load_calibration_set(a.calib, S, expected_mean=self.meta.mean,
                                      expected_std=self.meta.std, expected_colour=self.meta.colour)
            return (np.asarray(cs.images, np.float32), np.asarray(cs.obj_index, np.int64), None,
                    f"calibration set {a.calib} ({len(cs)} crops, sha256 {cs.sha256[:12]})")
        if a.data:
            images, index, geometry = [], [], []
            # calibrate on another split than the one scored, as a deployment would
            batches, _ = held_out_batches(a.data, self.cfg, self.meta, a.calib_split, n)
            for b in batches():
                images.append(np.asarray(b["image"], np.float32))
                index.append(np.asarray(b["obj_index"], np.int64))
                geometry.append(crop_geometry(b["K"], b["box"]))
            images, index, geometry = (np.concatenate(v)[:n] for v in (images, index, geometry))
            return (images, index, geometry if takes else None,
                    f"{len(images)} crops of {a.data}/{a.calib_split}")
        images = random_crops(self.meta, n, seed=1)
        index = np.arange(len(images), dtype=np.int64) % len(self.meta.objects)
        return (images, index, plausible_crop_geometry(len(images), seed=1) if takes else None,
                f"{len(images)} random smooth 8-bit images normalized by the "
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

    def end_to_end(self, files: dict[str, Path], backends: list[str]) -> list[dict]:
        """The runtime pipeline frame to pose on ONNX Runtime, and on OpenVINO int8 and bf16
        (tracked, undistorting) when those backends are measured too (`poselectr run --backend
        openvino [--precision bf16]`)."""
        a = self.args
        # (runtime, file, threads, undistort, tracked, float precision)
        plan = [("ort", p, t, True, False, "fp32") for p in ("int8", "fp32") for t in a.threads]
        plan.append(("ort", "int8", max(a.threads), False, False, "fp32"))
        plan.append(("ort", "int8", max(a.threads), True, True, "fp32"))  # tracking on, as `poselectr run` runs live
        if "openvino-int8" in backends:
            plan.append(("openvino", "int8", max(a.threads), True, True, "fp32"))
        if "openvino-bf16" in backends:
            plan.append(("openvino", "fp32", max(a.threads), True, True, "bf16"))
        workers = [Worker(f"e2e-{r}-{p if q == 'fp32' else q}-t{t}-{'undistort' if u else 'rectified'}"
                          f"{'-tracked' if k else ''}",
                          {"setup": "pipeline", "path": str(files[p]), "threads": t, "undistort": u,
                           "track": k, "backend": f"{r}-{p if q == 'fp32' else q}", "precision": q,
                           "runtime": "openvino" if r == "openvino" else "onnxruntime"}, self.logs)
                   for r, p, t, u, k, q in plan]
        rows = []
        for w in self._run(workers, a.e2e_frames, warmup=max(a.warmup, 10)):
            lat = latency_stats(w.rounds)
            rows.append({
                "backend": w.spec["backend"], "threads": w.spec["threads"],
                "undistort": w.spec["undistort"], "tracked": w.spec["track"], "frames": lat["runs"],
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
        batches, points = held_out_batches(a.data, self.cfg, self.meta, a.split, a.data_limit or None)
        out = {}
        for backend in backends:
            predictor = make_predictor(backend, self.model, model_file(backend, files), max(a.threads))
            summary = score(predict(predictor, batches(), self.meta.translation, self.meta.rotation,
                                    self.meta.objects),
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
        quantize_int8(fp32, int8, imgs, np.zeros(len(imgs), np.int64),
                      geometry=plausible_crop_geometry(len(imgs), seed=2) if meta.crop_geometry else None)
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
