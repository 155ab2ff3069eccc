"""PyTorch -> ONNX fp32: trace, simplify (onnxsim), check, stamp the runtime metadata, verify.

The exporter is torch's TorchScript tracer (`dynamo=False`), chosen because it writes exactly
the opset asked for (the dynamo exporter bumps to >= 18 and needs onnxscript); the opset in the
written file is checked, not assumed. The graph-Laplacian polynomials are registered buffers, so
they become constant initializers: no eigendecomposition or recursion survives in the graph,
which `check_static_graph` asserts.

Sparsemax is written sort-free by default ("fixed-point": Michelot's iteration unrolled, see
poselectr.layers.sparsemax): ONNX Runtime's TopK was the slowest single node of the int8 edge
model. Each attention layer gets the steps its scores need on the probe crops (the calibration
set when there is one) plus a margin, and the export is verified against the exact sort form.
"""

from __future__ import annotations

import io
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch

from runtime.errors import PoselectrError
from runtime.geometry import plausible_crop_geometry
from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT, OUTPUT_POSE, ModelMetadata
from runtime.model_file import set_metadata, write_model

SUPPORTED_OPSETS = range(13, 22)
# Ops that would mean the Laplacian basis is recomputed at run time, or a custom op crept in.
FORBIDDEN_OPS = {"Eig", "Eigh", "Svd", "Loop", "Scan", "If"}
SPARSEMAX_FORMS = ("fixed-point", "sort")
# Steps added to the most any probe row needed: scores the probes did not show may need more.
SPARSEMAX_STEP_MARGIN = 2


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
    sparsemax_form: str = "sort"
    sparsemax_steps: dict[str, int] = field(default_factory=dict)


def sparsemax_attention(model: torch.nn.Module) -> dict[str, torch.nn.Module]:
    """name -> each SpatialSelfAttention of `model` that normalizes with sparsemax."""
    from poselectr.layers.attention import SpatialSelfAttention

    return {name: m for name, m in model.named_modules()
            if isinstance(m, SpatialSelfAttention) and m.normalizer == "sparsemax"}


@torch.no_grad()
def fixed_point_steps_needed(model: torch.nn.Module, images: torch.Tensor,
                             obj_index: torch.Tensor, batch: int = 32) -> dict[str, int]:
    """name -> the steps Michelot's fixed point needs on that layer's scores for these inputs.

    Args:
        images: (N, 3, S, S) normalized crops; obj_index: (N,) int64.
    """
    from poselectr.layers.sparsemax import fixed_point_steps

    layers = sparsemax_attention(model)
    needed = dict.fromkeys(layers, 1)

    def hook(name):
        def record(module, inputs):
            needed[name] = max(needed[name], fixed_point_steps(module.scores(inputs[0])))
        return record

    handles = [m.register_forward_pre_hook(hook(n)) for n, m in layers.items()]
    try:
        for i in range(0, len(images), batch):
            model.features(images[i:i + batch])  # the attention blocks: the head is not needed
    finally:
        for h in handles:
            h.remove()
    return needed


@contextmanager
def fixed_point_sparsemax(model: torch.nn.Module, steps: dict[str, int]):
    """Trace-time switch: the named attention layers use the fixed point with these steps."""
    layers = sparsemax_attention(model)
    try:
        for name, k in steps.items():
            layers[name].fixed_point_steps = int(k)
        yield
    finally:
        for m in layers.values():
            m.fixed_point_steps = None


def export_onnx(model: torch.nn.Module, metadata: ModelMetadata, out_path: str | Path,
                opset: int = 17, dynamic_batch: bool = True, simplify: bool = True,
                sparsemax: str = "fixed-point",
                probe: tuple[np.ndarray, np.ndarray] | None = None) -> ExportInfo:
    """Export `model` (eval mode, fp32) to `out_path` atomically.

    Args:
        model: PoseLecTr taking (image (B,3,S,S), obj_index (B,)).
        metadata: the runtime contract written into `metadata_props`.
        opset: ONNX opset to write (13..21).
        dynamic_batch: keep the batch axis symbolic (else fixed to 1).
        sparsemax: "fixed-point" (sort-free, faster in ONNX Runtime) or "sort" (TopK).
        probe: (images (N,3,S,S) float32, obj_index (N,) int64[, geometry (N,3)]) crops like the deployed ones,
            e.g. the calibration set: the fixed point's steps are counted on them, and the
            export is checked against PyTorch on (up to 16 of) them. Default: random crops.
    """
    if opset not in SUPPORTED_OPSETS:
        raise PoselectrError(f"opset {opset} is not supported; use one of "
                             f"{SUPPORTED_OPSETS.start}..{SUPPORTED_OPSETS.stop - 1} (17 is tested)")
    if sparsemax not in SPARSEMAX_FORMS:
        raise PoselectrError(f"unknown sparsemax form {sparsemax!r}; use one of "
                             f"{', '.join(SPARSEMAX_FORMS)}")
    takes_geometry = getattr(getattr(model, "head", None), "geometry", None) is not None
    if takes_geometry != metadata.crop_geometry:
        raise PoselectrError(f"the metadata says crop_geometry={metadata.crop_geometry} but the model "
                             f"{'reads' if takes_geometry else 'does not read'} the crop geometry")
    t0 = time.perf_counter()
    model = model.float().eval().to(memory_format=torch.contiguous_format)
    s = metadata.input_size
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2 if dynamic_batch else 1, 3, s, s, generator=gen)
    idx = torch.zeros(x.shape[0], dtype=torch.long)
    checks = [(x, idx, torch.from_numpy(plausible_crop_geometry(x.shape[0], seed=0)))]
    if probe is not None:
        images, obj = torch.as_tensor(probe[0], dtype=torch.float32), torch.as_tensor(probe[1])
        if images.ndim != 4 or tuple(images.shape[1:]) != (3, s, s) or len(obj) != len(images):
            raise PoselectrError(f"probe crops must be (N, 3, {s}, {s}) with N object indices, "
                                 f"got {tuple(images.shape)} and {tuple(obj.shape)}")
        geo = (torch.as_tensor(probe[2], dtype=torch.float32)[:16] if len(probe) > 2 and probe[2] is not None
               else torch.from_numpy(plausible_crop_geometry(min(16, len(images)), seed=1)))
        checks.append((images[:16], obj[:16].long(), geo))
    else:
        images, obj = x, idx
    steps: dict[str, int] = {}
    if sparsemax == "fixed-point" and sparsemax_attention(model):
        steps = {name: k + SPARSEMAX_STEP_MARGIN
                 for name, k in fixed_point_steps_needed(model, images, obj.long()).items()}
    buf = io.BytesIO()
    names = [INPUT_IMAGE, INPUT_OBJECT] + ([INPUT_GEOMETRY] if takes_geometry else [])
    axes = {n: {0: "batch"} for n in [*names, OUTPUT_POSE]}
    args = (x, idx, checks[0][2]) if takes_geometry else (x, idx)
    with warnings.catch_warnings(), fixed_point_sparsemax(model, steps):
        warnings.simplefilter("ignore")  # tracer warnings on the input-shape checks
        torch.onnx.export(model, args, buf, input_names=names,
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
    diff = 0.0
    for xi, ii, gi in checks if dynamic_batch else [(c[0][:1], c[1][:1], c[2][:1]) for c in checks]:
        with torch.no_grad():
            ref = model(xi, ii, gi).numpy()  # the exact sort form: fixed_point_sparsemax is undone
        got = run_onnx_bytes(proto.SerializeToString(), xi.numpy(), ii.numpy(),
                             gi.numpy() if takes_geometry else None)
        diff = max(diff, float(np.abs(got - ref).max()))
    if not diff < 1e-3:
        raise RuntimeError(f"exported graph disagrees with PyTorch by {diff:.3g}; not written")
    write_model(proto, out_path)
    return ExportInfo(
        path=Path(out_path), opset=written, exporter="torch.onnx (TorchScript tracer)",
        nodes_before_simplify=nodes_before, nodes_after_simplify=len(proto.graph.node),
        op_types=sorted({n.op_type for n in proto.graph.node}), max_abs_diff_vs_torch=diff,
        seconds=time.perf_counter() - t0, notes=notes,
        sparsemax_form=sparsemax if steps else "sort", sparsemax_steps=steps,
    )


def check_static_graph(proto: onnx.ModelProto) -> None:
    """Standard ops only, no recomputed Laplacian: raise if the graph breaks the contract."""
    domains = {n.domain for n in proto.graph.node} - {"", "ai.onnx"}
    if domains:
        raise RuntimeError(f"exported graph uses custom op domains {domains}")
    bad = {n.op_type for n in proto.graph.node} & FORBIDDEN_OPS
    if bad:
        raise RuntimeError(f"exported graph contains {bad}: the graph basis is not a constant")


def run_onnx_bytes(model_bytes: bytes, images: np.ndarray, obj_index: np.ndarray,
                   geometry: np.ndarray | None = None) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(model_bytes, providers=["CPUExecutionProvider"])
    feeds = {INPUT_IMAGE: images.astype(np.float32), INPUT_OBJECT: obj_index.astype(np.int64)}
    if geometry is not None:
        feeds[INPUT_GEOMETRY] = geometry.astype(np.float32)
    return sess.run(None, feeds)[0]


def _opset(proto: onnx.ModelProto) -> int:
    return next(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx"))
