"""Where the int8 graph computes in float: Q/DQ rewrites `quantize_int8` runs on the quantized graph.

- `adds_in_float`: residual adds of two dequantized activations as float Sums, so they compute the
  same on every CPU (`--int8-adds float`);
- `boundaries_in_float`: no Q -> DQ pair where int8 computes nothing, on the image input and on
  Gemm/MatMul outputs that only float ops read (`--int8-boundaries float`).
"""

from __future__ import annotations

import onnx

from runtime.metadata import INPUT_IMAGE

# the ops that carry the products (multiply-accumulates) quantize_int8 quantizes
QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")


def adds_in_float(proto: onnx.ModelProto) -> int:
    """Turn every Add of two dequantized activations into a Sum, in place; returns how many.

    ONNX Runtime fuses DequantizeLinear x 2 -> Add -> QuantizeLinear into QLinearAdd, and its
    kernels round differently on x86-64 and ARM: on the edge model, one grey level in a few
    outputs of the sixth residual Add was the first difference between the two CPUs, every
    tensor before it bit for bit equal, and the blocks after it spread it to a 1.08 mm pose
    drift between them (200 validation crops; docs/RESULTS.md). Its QDQ fusion does not match
    Sum, the same addition, so the residual adds run in float (IEEE: the same on every CPU) and
    are requantized once after. The edge model's backbone is then bit-identical on the two CPUs
    (the first difference moves to the attention's QGemm) and their drift 0.64 mm, at the cost of
    float adds of tensors of at most 40 x 40 x 24 values there (not measured on ResNet presets,
    whose residual tensors are larger).
    """
    inits = {t.name for t in proto.graph.initializer}
    dequantized = {n.output[0] for n in proto.graph.node
                   if n.op_type == "DequantizeLinear" and n.input[0] not in inits}
    changed = 0
    for node in proto.graph.node:
        if node.op_type == "Add" and len(node.input) == 2 and all(i in dequantized for i in node.input):
            node.op_type = "Sum"
            changed += 1
    return changed


# ops that only move values: a DQ -> Reshape -> Q is requantized for the next int8 op
_DATA_MOVEMENT = ("Reshape", "Transpose", "Squeeze", "Unsqueeze", "Flatten")
# ops ONNX Runtime's QDQ fusion can run in int8 (QLinearAdd, QLinearConcat, ...) when their output
# is quantized again: a reader of these keeps its input's pair
_FUSABLE = ("Add", "Mul", "Concat", "MaxPool", "AveragePool", "GlobalAveragePool", "Resize", "Gather",
            "Softmax", "Sigmoid", "LeakyRelu", "Where", "Relu", "Clip", "Pad", "Split", "ArgMax")


def boundaries_in_float(proto: onnx.ModelProto) -> int:
    """Remove the Q -> DQ pairs where int8 computes nothing, in place; returns how many.

    - The image input, when only convs read it. Its three channels are normalised with their own
      mean and std, then quantized with one scale; the stem conv that reads it has 3 input
      channels (27 weights per output) and runs no slower in float (its weights stay
      int8-rounded, dequantized). That conv is the one product this moves to float.
    - A Gemm or MatMul output whose values reach only float ops (through reshapes and
      transposes): the GELU after the pose head's and the encoder's first Gemms, sparsemax after
      the attention scores, the residual adds after projections. ONNX Runtime still runs those
      products in int8 without the output's QuantizeLinear (QGemm with a float output,
      MatMulIntegerToFloat), so the pair only rounded the result to 8 bits before a float op.
      A reader that ONNX Runtime may run in int8 keeps the pair: a Conv, Gemm or MatMul, or an
      Add, Concat, MaxPool ... whose output is quantized again (its QDQ fusion's pattern).
    The removed pairs' scales and zero points are removed too.
    On the edge model (1,500 validation crops of data/synth_val): mean ADD drift against PyTorch
    2.12 -> 1.59 mm, 17 pairs, latency 0.975x (2 threads, AVX2 host); docs/RESULTS.md.
    """
    g = proto.graph
    inits = {t.name for t in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    readers: dict[str, list[onnx.NodeProto]] = {}
    for n in g.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    outputs = {o.name for o in g.output}

    def requantized(node: onnx.NodeProto) -> bool:
        return any(r.op_type == "QuantizeLinear" for o in node.output for r in readers.get(o, []))

    def reaches_int8(tensor: str) -> bool:
        """True when a reader of `tensor` (through data movement) may run in int8."""
        for r in readers.get(tensor, []):
            if r.op_type in _DATA_MOVEMENT and r.input[0] == tensor:
                if reaches_int8(r.output[0]):
                    return True
            elif (r.op_type == "QuantizeLinear" or r.op_type in QUANTIZED_OPS
                  or (r.op_type in _FUSABLE and requantized(r))):
                return True
        return tensor in outputs

    dropped = []
    for q in g.node:
        if q.op_type != "QuantizeLinear" or q.input[0] in inits:
            continue
        src = producer.get(q.input[0])
        dqs = readers.get(q.output[0], [])
        if not dqs or any(d.op_type != "DequantizeLinear" for d in dqs) or q.output[0] in outputs:
            continue
        if src is None:  # a graph input
            drop = q.input[0] == INPUT_IMAGE and all(
                d.output[0] not in outputs and all(r.op_type == "Conv" for r in readers.get(d.output[0], []))
                for d in dqs)
        elif src.op_type in ("Gemm", "MatMul"):
            drop = not any(reaches_int8(d.output[0]) for d in dqs)
        else:
            drop = False
        if drop:
            dropped.append((q, dqs))
    rename = {d.output[0]: q.input[0] for q, dqs in dropped for d in dqs}
    gone = {id(n) for q, dqs in dropped for n in (q, *dqs)}
    params = {i for q, dqs in dropped for n in (q, *dqs) for i in n.input[1:]}
    kept = [n for n in g.node if id(n) not in gone]
    for n in kept:
        for k, i in enumerate(n.input):
            if i in rename:
                n.input[k] = rename[i]
    del g.node[:]
    g.node.extend(kept)
    still_read = {i for n in kept for i in n.input}
    unused = [t for t in g.initializer if t.name in params and t.name not in still_read]
    for t in unused:
        g.initializer.remove(t)
    return len(dropped)
