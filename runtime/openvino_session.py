"""The same exported model on OpenVINO's CPU plugin (optional: `pip install openvino`).

It reads the .onnx file the ONNX Runtime session reads, with the same metadata contract (OpenVINO
exposes ONNX metadata_props as the model's rt_info "framework" entries) and the same input checks
and batching (`PoseSession.infer`). Settings: one stream, latency hint, `threads` threads, and
inference precision fp32: on CPUs with AMX or AVX512_BF16 OpenVINO would otherwise run the float
parts of a model in bf16, which moves poses by millimetres.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from runtime.metadata import INPUT_IMAGE, INPUT_OBJECT, METADATA_KEY, OUTPUT_POSE
from runtime.model_file import parse_metadata
from runtime.session import ModelLoadError, PoseSession


class OpenVinoSession(PoseSession):
    """An exported PoseLecTr model compiled by OpenVINO for the CPU (see module doc).

    Attributes: as `PoseSession`; `providers` is ["openvino:CPU"].
    """

    def __init__(self, path: str | os.PathLike, *, threads: int = 2) -> None:
        try:
            import openvino as ov
        except ImportError as e:
            raise ModelLoadError("the openvino backend needs the openvino package: pip install openvino") from e
        self.path = Path(path)
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
            raise ModelLoadError(f"threads must be a whole number >= 0 (0: automatic), got {threads!r}")
        if not self.path.is_file() or self.path.stat().st_size == 0:
            raise ModelLoadError(f"model file {self.path} does not exist or is empty")
        core = ov.Core()
        try:
            model = core.read_model(str(self.path))
        except Exception as e:  # OpenVINO raises RuntimeError subclasses with long C++ traces
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ModelLoadError(f"{self.path} is not a loadable ONNX model for OpenVINO {ov.get_version()}: "
                                 f"{first}") from None
        props = {}
        if model.has_rt_info(["framework", METADATA_KEY]):
            props[METADATA_KEY] = model.get_rt_info(["framework", METADATA_KEY]).astype(str)
        self.metadata = parse_metadata(self.path, props)
        self.input_size = self.metadata.input_size
        names = {n for i in model.inputs for n in i.get_names()}
        missing = [n for n in (INPUT_IMAGE, INPUT_OBJECT) if n not in names]
        if missing or not any(OUTPUT_POSE in o.get_names() for o in model.outputs):
            raise ModelLoadError(f"{self.path}: a poselectr model takes '{INPUT_IMAGE}' and '{INPUT_OBJECT}' "
                                 f"and returns '{OUTPUT_POSE}' (inputs: {sorted(names)})")
        batch = model.input(INPUT_IMAGE).get_partial_shape()[0]
        self.batch_size = batch.get_length() if batch.is_static else None
        config = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                  "INFERENCE_PRECISION_HINT": "f32"}
        self._compiled = core.compile_model(model, "CPU", config)
        self._request = self._compiled.create_infer_request()
        self._output = self._compiled.output(OUTPUT_POSE)
        self.providers = ["openvino:CPU"]

    def _run(self, images: np.ndarray, obj_index: np.ndarray) -> np.ndarray:
        result = self._request.infer({INPUT_IMAGE: images, INPUT_OBJECT: obj_index})
        pose = np.asarray(result[self._output])
        if pose.shape != (images.shape[0], 12):
            raise ModelLoadError(f"{self.path}: output '{OUTPUT_POSE}' has shape {pose.shape} for a batch of "
                                 f"{images.shape[0]}, expected ({images.shape[0]}, 12)")
        return pose.astype(np.float32, copy=True)  # the request reuses its output buffer
