"""The same exported model on OpenVINO's CPU plugin (optional: `pip install openvino`).

It reads the .onnx file the ONNX Runtime session reads, with the same metadata contract (OpenVINO
exposes ONNX metadata_props as the model's rt_info "framework" entries) and the same input checks
and batching (`PoseSession.infer`). Settings: one stream, latency hint, `threads` threads, and
inference precision fp32: on CPUs with AMX or AVX512_BF16 OpenVINO would otherwise run the float
parts of a model in bf16, which moves poses by millimetres; `precision="bf16"` asks for exactly
that, on CPUs that have it (`--precision bf16`: the edge fp32 file 0.55-0.64x OpenVINO int8's time on
the Dec 25 host at the same accuracy, with more drift; docs/BENCHMARKS.md).

A model exported with a dynamic batch axis is compiled once per batch size it is run at, with that
size fixed (up to `STATIC_BATCHES` sizes, then one dynamic compile for the rest): OpenVINO's CPU
plugin runs a dynamic-shape graph through per-call shape inference and allocation, which cost
0.55 ms of a 2.5 ms batch-1 call of the edge int8 model here (dynamic 2.45-2.66 ms vs static
1.90-2.08 ms, 1 thread); a live loop runs at one size, so it pays one compile (0.7 s measured).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from runtime.errors import first_line
from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT, METADATA_KEY, OUTPUT_POSE
from runtime.model_file import parse_metadata
from runtime.session import ModelLoadError, PoseSession, check_precision

STATIC_BATCHES = 4


class OpenVinoSession(PoseSession):
    """An exported PoseLecTr model compiled by OpenVINO for the CPU (see module doc).

    Attributes: as `PoseSession`; `providers` is ["openvino:CPU"] (["openvino:CPU:bf16"] with
    `precision` "bf16": the float operations in bf16); `precision`: "fp32" or "bf16".
    """

    def __init__(self, path: str | os.PathLike, *, threads: int = 2, precision: str = "fp32") -> None:
        check_precision("openvino", precision)  # before the import: a typo should not load OpenVINO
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
        if precision == "bf16" and "BF16" not in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            # OpenVINO would quietly run fp32: a user timing bf16 would be timing something else
            raise ModelLoadError("--precision bf16 needs a CPU with bf16 arithmetic (AVX512_BF16 or AMX), "
                                 "and OpenVINO finds none on this one; use --precision fp32")
        try:
            model = core.read_model(str(self.path))
        except Exception as e:  # OpenVINO raises RuntimeError subclasses with long C++ traces
            raise ModelLoadError(f"{self.path} is not a loadable ONNX model for OpenVINO {ov.get_version()}: "
                                 f"{first_line(e)}") from None
        props = {}
        if model.has_rt_info(["framework", METADATA_KEY]):
            props[METADATA_KEY] = model.get_rt_info(["framework", METADATA_KEY]).astype(str)
        self.metadata = parse_metadata(self.path, props)
        self.input_size = self.metadata.input_size
        names = {n for i in model.inputs for n in i.get_names()}
        wanted = (INPUT_IMAGE, INPUT_OBJECT) + ((INPUT_GEOMETRY,) if self.metadata.crop_geometry else ())
        missing = [n for n in wanted if n not in names]
        if missing or len(model.inputs) != len(wanted) or not any(OUTPUT_POSE in o.get_names() for o in model.outputs):
            raise ModelLoadError(f"{self.path}: this poselectr model takes {', '.join(map(repr, wanted))} "
                                 f"and returns '{OUTPUT_POSE}' (inputs: {sorted(names)}); re-export it")
        batch = model.input(INPUT_IMAGE).get_partial_shape()[0]
        self.batch_size = batch.get_length() if batch.is_static else None
        self._core = core
        self._model = model
        self._config = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                        "INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32"}
        self.precision = precision
        # batch size (None: the graph's own shapes) -> (infer request, pose output port)
        self._requests: dict[int | None, tuple] = {}
        # compiled now, so that a graph OpenVINO cannot compile fails here and the first frame of a
        # live loop (batch 1) does not pay for it
        self._request_for(None if self.batch_size is not None else 1)
        self.providers = ["openvino:CPU" + (":bf16" if precision == "bf16" else "")]

    def _request_for(self, batch: int | None) -> tuple:
        """The infer request of a compile with batch `batch` fixed (None: the file's shapes)."""
        if batch not in self._requests:
            model = self._model
            if batch is not None:
                model = model.clone()
                S = self.input_size
                shapes = {INPUT_IMAGE: [batch, 3, S, S], INPUT_OBJECT: [batch]}
                if self.metadata.crop_geometry:
                    shapes[INPUT_GEOMETRY] = [batch, 3]
                model.reshape(shapes)
            try:
                compiled = self._core.compile_model(model, "CPU", self._config)
            except Exception as e:
                raise ModelLoadError(f"OpenVINO cannot compile {self.path} for the CPU"
                                     f"{'' if batch is None else f' at batch {batch}'}: {first_line(e)}") from None
            self._requests[batch] = (compiled.create_infer_request(), compiled.output(OUTPUT_POSE))
        return self._requests[batch]

    def _run(self, images: np.ndarray, obj_index: np.ndarray, geometry: np.ndarray | None = None) -> np.ndarray:
        B = images.shape[0]
        key = None
        if self.batch_size is None and (B in self._requests  # the live loop: one lookup per frame
                                        or sum(k is not None for k in self._requests) < STATIC_BATCHES):
            key = B
        request, output = self._request_for(key)
        result = request.infer(self._feeds(images, obj_index, geometry))
        pose = np.asarray(result[output])
        if pose.shape != (images.shape[0], 12):
            raise ModelLoadError(f"{self.path}: output '{OUTPUT_POSE}' has shape {pose.shape} for a batch of "
                                 f"{images.shape[0]}, expected ({images.shape[0]}, 12)")
        return pose.astype(np.float32, copy=True)  # the request reuses its output buffer

