"""FLOPs of a graph, counted from its nodes after shape inference (2 per multiply-accumulate).

Counted at export and written to the manifest, so `sharp-bench` on an edge device can put each
stage's achieved GFLOP/s beside the machine's peak without parsing ONNX itself. Only the ops that carry
the cost are counted (Conv, ConvTranspose, MatMul, Gemm); element-wise work is a few percent at most.
"""

from __future__ import annotations

import math

import onnx
from onnx import shape_inference

from runtime.core.facts import DEPTH_INPUT_SIZE


def _shapes(model: onnx.ModelProto, batch: int, sizes: dict[str, int]) -> dict[str, list[int]]:
    """Every tensor's shape with the graph inputs pinned to concrete sizes (so Reshapes resolve)."""
    pinned = onnx.ModelProto()
    pinned.CopyFrom(model)
    for vi in pinned.graph.input:
        for d in vi.type.tensor_type.shape.dim:
            if not d.HasField("dim_value"):
                d.dim_value = batch if d.dim_param == "batch" else sizes.get(d.dim_param, 1)

    def dims(vi) -> list[int]:
        return [d.dim_value if d.HasField("dim_value") else batch for d in vi.type.tensor_type.shape.dim]

    inferred = shape_inference.infer_shapes(pinned, data_prop=True)
    g = inferred.graph
    shapes = {vi.name: dims(vi) for vi in list(g.value_info) + list(g.input) + list(g.output)}
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
    return shapes


# pose.onnx's free depth-map size: the depth net's output
DEFAULT_SIZES = {"depth_h": DEPTH_INPUT_SIZE, "depth_w": DEPTH_INPUT_SIZE}


def count_flops(model: onnx.ModelProto, batch: int = 1, sizes: dict[str, int] | None = None) -> int:
    """FLOPs for one forward at `batch`; other symbolic input dims from `sizes`."""
    shapes = _shapes(model, batch, {**DEFAULT_SIZES, **(sizes or {})})
    total = 0
    for node in model.graph.node:
        try:
            if node.op_type in ("Conv", "ConvTranspose"):
                w = shapes[node.input[1]]  # (out, in/groups, k...) or (in, out/groups, k...): groups are in it
                if node.op_type == "Conv":
                    out = shapes[node.output[0]]
                    macs = math.prod(out) * (w[1] * math.prod(w[2:]))
                else:
                    x = shapes[node.input[0]]
                    macs = math.prod(x) * (w[1] * math.prod(w[2:]))
                total += 2 * macs
            elif node.op_type in ("MatMul", "Gemm"):
                a = shapes[node.input[0]]
                out = shapes[node.output[0]]
                trans_a = next((x.i for x in node.attribute if x.name == "transA"), 0)
                k = a[-2] if (node.op_type == "Gemm" and trans_a) else a[-1]
                total += 2 * math.prod(out) * k
        except KeyError:
            continue  # a shape inference could not resolve: skip rather than guess
    return total
