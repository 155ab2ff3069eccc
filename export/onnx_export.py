"""PyTorch -> ONNX fp32: trace, simplify (onnxsim), check, stamp the runtime metadata, verify.

The exporter is torch's TorchScript tracer (`dynamo=False`), chosen because it writes exactly
the opset asked for (the dynamo exporter bumps to >= 18 and needs onnxscript); the opset in the
written file is checked, not assumed. The graph-Laplacian polynomials are registered buffers, so
they become constant initializers: no eigendecomposition or recursion survives in the graph,
which `check_static_graph` asserts.
"""

from __future__ import annotations

import io
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch

from runtime.errors import PoselectrError
from runtime.metadata import (INPUT_IMAGE, INPUT_OBJECT, METADATA_KEY, OUTPUT_POSE,
                              ModelMetadata)

SUPPORTED_OPSETS = range(13, 22)
# Ops that would mean the Laplacian basis is recomputed at run time, or a custom op crept in.
FORBIDDEN_OPS = {"Eig", "Eigh", "Svd", "Loop", "Scan", "If"}


@dataclass
class ExportInfo:
    path: Path
    opset: int
    exporter: str
    nodes_before_simplify: int
    nodes_after_simplify: int
    op_types: list[str]
    max_abs_diff_vs_torch: float
    seconds: float
    notes: list[str] = field(default_factory=list)


def export_onnx(model: torch.nn.Module, metadata: ModelMetadata, out_path: str | Path,
                opset: int = 17, dynamic_batch: bool = True, simplify: bool = True) -> ExportInfo:
    """Export `model` (eval mode, fp32) to `out_path` atomically.

    Args:
        model: PoseLecTr taking (image (B,3,S,S), obj_index (B,)).
        metadata: the runtime contract written into `metadata_props`.
        opset: ONNX opset to write (13..21).
        dynamic_batch: keep the batch axis symbolic (else fixed to 1).
    """
    if opset not in SUPPORTED_OPSETS:
        raise PoselectrError(f"opset {opset} is not supported; use one of "
                             f"{SUPPORTED_OPSETS.start}..{SUPPORTED_OPSETS.stop - 1} (17 is tested)")
    t0 = time.perf_counter()
    model = model.float().eval().to(memory_format=torch.contiguous_format)
    s = metadata.input_size
    x = torch.randn(2 if dynamic_batch else 1, 3, s, s, generator=torch.Generator().manual_seed(0))
    idx = torch.zeros(x.shape[0], dtype=torch.long)
    buf = io.BytesIO()
    axes = {INPUT_IMAGE: {0: "batch"}, INPUT_OBJECT: {0: "batch"}, OUTPUT_POSE: {0: "batch"}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings on the input-shape checks
        torch.onnx.export(model, (x, idx), buf, input_names=[INPUT_IMAGE, INPUT_OBJECT],
                          output_names=[OUTPUT_POSE], opset_version=opset, dynamo=False,
                          dynamic_axes=axes if dynamic_batch else None, do_constant_folding=True)
    proto = onnx.load_from_string(buf.getvalue())
    written = _opset(proto)
    if written != opset:
        raise PoselectrError(f"exporter wrote opset {written}, not the {opset} asked for")
    nodes_before = len(proto.graph.node)
    notes = []
    if simplify:
        import onnxsim

        simplified, ok = onnxsim.simplify(proto)
        if ok:
            proto = simplified
        else:
            notes.append("onnxsim could not validate its result; kept the unsimplified graph")
    onnx.checker.check_model(proto, full_check=True)
    check_static_graph(proto)
    set_metadata(proto, metadata)
    with torch.no_grad():
        ref = model(x, idx).numpy()
    got = run_onnx_bytes(proto.SerializeToString(), x.numpy(), idx.numpy())
    diff = float(np.abs(got - ref).max())
    if not diff < 1e-3:
        raise RuntimeError(f"exported graph disagrees with PyTorch by {diff:.3g}; not written")
    write_model_atomic(proto, out_path)
    return ExportInfo(
        path=Path(out_path), opset=written, exporter="torch.onnx (TorchScript tracer)",
        nodes_before_simplify=nodes_before, nodes_after_simplify=len(proto.graph.node),
        op_types=sorted({n.op_type for n in proto.graph.node}), max_abs_diff_vs_torch=diff,
        seconds=time.perf_counter() - t0, notes=notes,
    )


def check_static_graph(proto: onnx.ModelProto) -> None:
    """Standard ops only, no recomputed Laplacian: raise if the graph breaks the contract."""
    domains = {n.domain for n in proto.graph.node} - {"", "ai.onnx"}
    if domains:
        raise RuntimeError(f"exported graph uses custom op domains {domains}")
    bad = {n.op_type for n in proto.graph.node} & FORBIDDEN_OPS
    if bad:
        raise RuntimeError(f"exported graph contains {bad}: the graph basis is not a constant")


def set_metadata(proto: onnx.ModelProto, metadata: ModelMetadata) -> None:
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, metadata.to_json()


def write_model_atomic(proto: onnx.ModelProto, path: str | Path) -> None:
    """Serialize into a temporary file beside `path`, then rename: never a half-written model."""
    from poselectr.checkpoint import atomic_write_bytes

    data = proto.SerializeToString()
    atomic_write_bytes(Path(path), lambda f: f.write(data))


def run_onnx_bytes(model_bytes: bytes, images: np.ndarray, obj_index: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    return sess.run(None, {INPUT_IMAGE: images.astype(np.float32),
                           INPUT_OBJECT: obj_index.astype(np.int64)})[0]


def _opset(proto: onnx.ModelProto) -> int:
    return next(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx"))
