"""An onnxruntime session for an exported PoseLecTr model, checked against its metadata.

Loading refuses, with a message naming the file and the fix, anything that would otherwise fail
later or silently give wrong poses: a missing or non-ONNX file, a model without poselectr
metadata or of an unknown schema, and a graph whose inputs disagree with the metadata.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from runtime.errors import PoselectrError, first_line
from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT, OUTPUT_POSE, MetadataError, ModelMetadata
from runtime.model_file import parse_metadata

OPTIMIZATION_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


class ModelLoadError(PoselectrError):
    """The model file is missing or unreadable, or the session options are invalid."""


def _ort_errors() -> tuple[type[BaseException], ...]:
    # onnxruntime's load errors (InvalidProtobuf, Fail, NoSuchFile, ...) derive from Exception
    # directly, not from one base class, so collect them from the binding module.
    try:
        from onnxruntime.capi import onnxruntime_pybind11_state as state
    except ImportError:  # a build that moved the module: fall back to what it raises
        return (RuntimeError,)
    errors = tuple(
        v for v in vars(state).values() if isinstance(v, type) and issubclass(v, Exception)
    )
    return errors + (RuntimeError,)


class PoseSession:
    """An exported PoseLecTr model ready to run.

    Session options aim at low latency for one frame at a time on a small CPU: the graph runs
    sequentially on `threads` intra-op threads. Spinning (idle threads busy-waiting for the next
    job) is off by default: on a 2-core device it would take the cores from the capture thread
    and the preprocessing between inferences, which costs more than the wake-up it saves
    (measured on this workplace's 2-core machine, a 128x128 conv net at batch 1 with three
    640x480 blurs between runs: loop median 2.3-3.0 ms without spinning, 3.3-8.1 ms with).

    Attributes:
        path: the model file.
        metadata: the model's runtime contract.
        input_size: side S [px] of the square input crop.
        batch_size: the graph's fixed batch size, or None when the batch axis is dynamic.
        providers: the execution providers in use, in priority order.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        threads: int = 2,
        providers: Sequence[str] | None = None,
        optimization: str = "all",
        spinning: bool = False,
    ) -> None:
        """Load and check a model.

        Args:
            path: the exported .onnx file.
            threads: intra-op threads; 0 lets onnxruntime pick (one per core).
            providers: execution providers in priority order (default: CPU only).
            optimization: graph optimization level, one of `OPTIMIZATION_LEVELS`.
            spinning: whether idle intra-op threads busy-wait between runs.

        Raises:
            ModelLoadError: missing/unreadable/non-ONNX file, bad options, wrong graph I/O.
            MetadataError: no poselectr metadata, unknown schema, or metadata that disagrees
                with the graph.
        """
        self.path = Path(path)
        options = self._options(threads, optimization, spinning)
        providers = self._check_providers(providers)
        if not self.path.exists():
            raise ModelLoadError(f"model file {self.path} does not exist")
        if not self.path.is_file():
            raise ModelLoadError(f"model path {self.path} is not a file")
        if self.path.stat().st_size == 0:
            raise ModelLoadError(f"model file {self.path} is empty")
        try:
            self._session = ort.InferenceSession(
                str(self.path), sess_options=options, providers=providers
            )
        except _ort_errors() as e:
            raise ModelLoadError(
                f"{self.path} is not a loadable ONNX model (truncated, not ONNX, or needs a newer "
                f"onnxruntime than {ort.__version__}); onnxruntime says: {first_line(e)}"
            ) from None
        self.providers = list(self._session.get_providers())
        self.metadata = self._read_metadata()
        self.input_size = self.metadata.input_size
        self.batch_size = self._check_io()

    # --- loading ----------------------------------------------------------------------------

    @staticmethod
    def _options(threads: int, optimization: str, spinning: bool) -> ort.SessionOptions:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
            raise ModelLoadError(f"threads must be a whole number >= 0 (0: automatic), got {threads!r}")
        if optimization not in OPTIMIZATION_LEVELS:
            raise ModelLoadError(
                f"unknown graph optimization level {optimization!r}; choose one of "
                f"{', '.join(OPTIMIZATION_LEVELS)}"
            )
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        # One frame's graph is a chain of ops: parallel branches would only add scheduling.
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.inter_op_num_threads = 1
        so.graph_optimization_level = OPTIMIZATION_LEVELS[optimization]
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "0")
        so.log_severity_level = 3  # errors only: warnings about unused initializers are noise here
        return so

    @staticmethod
    def _check_providers(providers: Sequence[str] | None) -> list[str]:
        if providers is None:
            return ["CPUExecutionProvider"]
        if isinstance(providers, str):
            providers = [providers]
        providers = list(providers)
        if not providers:
            raise ModelLoadError("at least one execution provider is needed")
        available = ort.get_available_providers()
        missing = [p for p in providers if p not in available]
        if missing:
            raise ModelLoadError(
                f"execution provider(s) {', '.join(missing)} not available in this onnxruntime "
                f"build (available: {', '.join(available)})"
            )
        return providers

    def _read_metadata(self) -> ModelMetadata:
        return parse_metadata(self.path, self._session.get_modelmeta().custom_metadata_map)

    def _check_io(self) -> int | None:
        inputs = {i.name: i for i in self._session.get_inputs()}
        outputs = {o.name: o for o in self._session.get_outputs()}
        expected_in = {INPUT_IMAGE: "tensor(float)", INPUT_OBJECT: "tensor(int64)"}
        if self.metadata.crop_geometry:
            expected_in[INPUT_GEOMETRY] = "tensor(float)"
        elif INPUT_GEOMETRY in inputs:
            raise MetadataError(f"{self.path}: the graph takes '{INPUT_GEOMETRY}' but its metadata does not "
                                "say crop_geometry; the metadata does not belong to this graph, re-export the model")
        for name, dtype in expected_in.items():
            if name not in inputs:
                raise ModelLoadError(
                    f"{self.path} has no input '{name}' (inputs: {', '.join(inputs)}); a poselectr "
                    f"model takes '{INPUT_IMAGE}' and '{INPUT_OBJECT}'"
                )
            if inputs[name].type != dtype:
                raise ModelLoadError(
                    f"{self.path}: input '{name}' is {inputs[name].type}, expected {dtype}"
                )
        extra = set(inputs) - set(expected_in)
        if extra:
            raise ModelLoadError(f"{self.path}: unexpected extra inputs {sorted(extra)}")
        if OUTPUT_POSE not in outputs:
            raise ModelLoadError(
                f"{self.path} has no output '{OUTPUT_POSE}' (outputs: {', '.join(outputs)})"
            )
        shape = inputs[INPUT_IMAGE].shape
        S = self.metadata.input_size
        if len(shape) != 4:
            raise ModelLoadError(
                f"{self.path}: input '{INPUT_IMAGE}' has shape {shape}, expected (B, 3, S, S)"
            )
        if isinstance(shape[1], int) and shape[1] != 3:
            raise ModelLoadError(
                f"{self.path}: input '{INPUT_IMAGE}' has {shape[1]} channels, expected 3"
            )
        for d in shape[2:]:
            # dynamic spatial axes (a name or None) accept any size, so only fixed ones can disagree
            if isinstance(d, int) and d != S:
                raise MetadataError(
                    f"{self.path}: the graph's input '{INPUT_IMAGE}' is {shape[2]}x{shape[3]} but its "
                    f"metadata says input_size {S}; the metadata does not belong to this graph, "
                    "re-export the model"
                )
        out_shape = outputs[OUTPUT_POSE].shape
        if len(out_shape) != 2 or (isinstance(out_shape[1], int) and out_shape[1] != 12):
            raise ModelLoadError(
                f"{self.path}: output '{OUTPUT_POSE}' has shape {out_shape}, expected (B, 12)"
            )
        batch = shape[0]
        return batch if isinstance(batch, int) and batch > 0 else None

    # --- running ----------------------------------------------------------------------------

    def infer(self, images: np.ndarray, obj_index: np.ndarray, geometry: np.ndarray | None = None) -> np.ndarray:
        """Run the model.

        Args:
            images: (B, 3, S, S) preprocessed crops, float32 (see `runtime.preprocess`).
            obj_index: (B,) int64 index of each crop's object in `metadata.objects`.
            geometry: (B, 3) `runtime.geometry.crop_geometry` of each crop's box; required by a
                model with `metadata.crop_geometry`, ignored by the others.

        Returns:
            (B, 12) float32 raw outputs: 9 rotation entries (row-major), 3 translation codes.
        """
        S = self.input_size
        if not isinstance(images, np.ndarray) or images.ndim != 4 or images.shape[1:] != (3, S, S):
            shape = getattr(images, "shape", type(images).__name__)
            raise PoselectrError(f"images must have shape (B, 3, {S}, {S}), got {shape}")
        if images.dtype != np.float32:
            raise PoselectrError(f"images must be float32, got {images.dtype}")
        obj_index = np.asarray(obj_index)
        if obj_index.shape != (images.shape[0],):
            raise PoselectrError(
                f"obj_index must have shape ({images.shape[0]},) for {images.shape[0]} images, "
                f"got {obj_index.shape}"
            )
        if obj_index.dtype.kind not in "iu":
            raise PoselectrError(f"obj_index must be integers, got {obj_index.dtype}")
        n = len(self.metadata.objects)
        if obj_index.size and (obj_index.min() < 0 or obj_index.max() >= n):
            raise PoselectrError(f"obj_index values must lie in [0, {n}), got {obj_index.tolist()}")
        B = images.shape[0]
        geometry = self._check_geometry(geometry, B)
        if B == 0:
            return np.zeros((0, 12), dtype=np.float32)
        images = np.ascontiguousarray(images)
        obj_index = obj_index.astype(np.int64, copy=False)
        b = self.batch_size
        if b is None or b == B:
            return self._run(images, obj_index, geometry)
        # a graph exported with a fixed batch: run in chunks, padding the last one by repetition
        out = []
        for start in range(0, B, b):
            img, idx = images[start : start + b], obj_index[start : start + b]
            geo = None if geometry is None else geometry[start : start + b]
            k = img.shape[0]
            if k < b:
                pad = np.arange(b - k) % k
                img = np.concatenate([img, img[pad]])
                idx = np.concatenate([idx, idx[pad]])
                geo = None if geo is None else np.concatenate([geo, geo[pad]])
            out.append(self._run(img, idx, geo)[:k])
        return np.concatenate(out)

    def _check_geometry(self, geometry, B: int) -> np.ndarray | None:
        """The (B, 3) float32 crop geometry the graph takes, or None for a graph without it."""
        if not self.metadata.crop_geometry:
            return None
        if geometry is None:
            raise PoselectrError(f"{self.path} reads each crop's place in the frame: pass "
                                 "geometry=runtime.geometry.crop_geometry(K, boxes) with the crops")
        geometry = np.asarray(geometry)
        if geometry.shape != (B, 3) or geometry.dtype.kind != "f" or not np.all(np.isfinite(geometry)):
            raise PoselectrError(f"geometry must be ({B}, 3) finite floats, one row per crop "
                                 f"(runtime.geometry.crop_geometry), got shape {geometry.shape} {geometry.dtype}")
        return np.ascontiguousarray(geometry, dtype=np.float32)

    def warmup(self, runs: int = 2) -> None:
        """Run the model on zeros so that the first real frame's latency is not the arena's
        first allocation and the kernels' first dispatch."""
        b = self.batch_size or 1
        x = np.zeros((b, 3, self.input_size, self.input_size), np.float32)
        geo = np.zeros((b, 3), np.float32) if self.metadata.crop_geometry else None
        for _ in range(runs):
            self._run(x, np.zeros(b, np.int64), geo)

    def _feeds(self, images: np.ndarray, obj_index: np.ndarray, geometry: np.ndarray | None) -> dict:
        feeds = {INPUT_IMAGE: images, INPUT_OBJECT: obj_index}
        if geometry is not None:
            feeds[INPUT_GEOMETRY] = geometry
        return feeds

    def _run(self, images: np.ndarray, obj_index: np.ndarray, geometry: np.ndarray | None = None) -> np.ndarray:
        (pose,) = self._session.run([OUTPUT_POSE], self._feeds(images, obj_index, geometry))
        pose = np.asarray(pose)
        if pose.shape != (images.shape[0], 12):
            raise ModelLoadError(
                f"{self.path}: output '{OUTPUT_POSE}' has shape {pose.shape} for a batch of "
                f"{images.shape[0]}, expected ({images.shape[0]}, 12)"
            )
        return pose.astype(np.float32, copy=False)

    def __repr__(self) -> str:
        names = ", ".join(f"{o.obj_id}:{o.name}" for o in self.metadata.objects)
        return (
            f"{type(self).__name__}({self.path.name}, S={self.input_size}, {self.metadata.precision}, "
            f"translation={self.metadata.translation}, objects=[{names}], providers={self.providers})"
        )


BACKENDS = ("onnxruntime", "openvino")


def check_precision(backend: str, precision: str) -> None:
    """A one-line `ModelLoadError` unless `backend` can run float operations in `precision`
    ("fp32" everywhere, "bf16" on openvino only); callers check before minutes of loading."""
    from runtime.arg_types import PRECISIONS

    if precision not in PRECISIONS:
        raise ModelLoadError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "fp32" and backend != "openvino":
        raise ModelLoadError(f"--precision {precision} is OpenVINO's (--backend openvino); ONNX Runtime's "
                             "CPU provider runs the file's float operations in fp32")


def open_session(path: str | os.PathLike, backend: str = "onnxruntime", *, threads: int = 2,
                 precision: str = "fp32", **options) -> PoseSession:
    """A session on `backend` for an exported model; both read the same file and metadata.

    Args:
        path: the exported .onnx file.
        backend: "onnxruntime" (the base install) or "openvino" (`pip install openvino`).
        threads: intra-op threads.
        precision: what the float operations run in: "fp32", or "bf16" (openvino only, on CPUs
            with AVX512_BF16 or AMX).
        options: backend options (onnxruntime: providers, optimization, spinning).
    """
    if backend in BACKENDS:  # an unknown backend is named below, whatever the precision
        check_precision(backend, precision)
    if backend == "onnxruntime":
        return PoseSession(path, threads=threads, **options)
    if backend == "openvino":
        if options:
            raise ModelLoadError(f"options {sorted(options)} are onnxruntime's; the openvino backend takes threads")
        from runtime.openvino_session import OpenVinoSession

        return OpenVinoSession(path, threads=threads, precision=precision)
    raise ModelLoadError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
