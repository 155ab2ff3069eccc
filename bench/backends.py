"""The backends `poselectr bench` measures: their names, the spec of each one's measurement
process, which model file each runs, which ones this machine can run (and why not), the
OpenVINO CPU settings, and a predictor per backend for the accuracy table."""

from __future__ import annotations

from pathlib import Path

BACKENDS = ("torch-fp32", "ort-fp32", "ort-int8", "openvino-fp32", "openvino-int8", "openvino-bf16")


def backend_spec(backend: str, files: dict[str, Path], threads: int, batch: int, size: int) -> dict:
    """The measurement-process spec of one table backend."""
    common = {"backend": backend, "threads": threads, "batch": batch, "input_size": size}
    if backend == "torch-fp32":
        return {"setup": "torch", "checkpoint": str(files["checkpoint"]), **common}
    if backend.startswith("ort"):
        return {"setup": "ort", "path": str(model_file(backend, files)), **common}
    return {"setup": "openvino", "path": str(model_file(backend, files)),
            "precision": "bf16" if backend.endswith("bf16") else "f32", **common}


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


def ov_config(threads: int, precision: str = "f32") -> dict:
    """OpenVINO CPU settings for one stream of low-latency inference on `threads` threads."""
    return {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
            # fp32 means fp32: OpenVINO would otherwise pick bf16 on AMX / AVX512_BF16 CPUs
            "INFERENCE_PRECISION_HINT": precision}


def make_predictor(backend: str, model, path: Path, threads: int):
    """fn(images (B,3,S,S) float32, obj_index (B,) int64, geometry (B,3)) -> (B, 12), for
    evaluate.predict."""
    import numpy as np

    if backend == "torch-fp32":
        import torch

        from poselectr.evaluate import torch_predictor

        torch.set_num_threads(threads)
        return torch_predictor(model)
    if backend.startswith("ort"):
        from runtime.session import PoseSession

        return PoseSession(path, threads=threads).infer
    import openvino as ov

    from bench.setups import _openvino_feed

    compiled = ov.Core().compile_model(
        str(path), "CPU", ov_config(threads, "bf16" if backend.endswith("bf16") else "f32"))

    def ov_predict(images, obj_index, geometry):
        res = compiled(_openvino_feed(compiled, images, obj_index, geometry))
        return np.asarray(res[compiled.output(0)], np.float32)

    return ov_predict
