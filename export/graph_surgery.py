"""Graph surgery the reduced-precision conversions need: node names, the fp32 pre/post-processing
boundary, cast clean-up, topological order, and ConvTranspose as Conv + DepthToSpace.

The boundary is every node before the first or after the last Conv/MatMul/Gemm on its path (the pose
graph's depth masking and ImageNet normalisation, its soft-argmax and pinhole lifting, the depth head's
final ReLU, the detector's box decoding): `export.precision` keeps those in fp32.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np
import onnx

from export.writer import ExportError

HEAVY_OPS = frozenset({"Conv", "ConvTranspose", "MatMul", "Gemm"})


def name_nodes(model: onnx.ModelProto) -> None:
    """Give unnamed nodes unique names: block and exclude lists address nodes by name."""
    seen = {n.name for n in model.graph.node if n.name}
    for i, node in enumerate(model.graph.node):
        if not node.name:
            name = f"{node.op_type}_sharp_{i}"
            while name in seen:
                name += "_"
            node.name = name
            seen.add(name)


def boundary_nodes(model: onnx.ModelProto) -> set[str]:
    """Names of nodes before the first or after the last heavy op (Conv/MatMul/Gemm) on every path.

    A node is in the trunk when it is both downstream of some heavy op and upstream of one; everything
    else is the graph's own pre/post-processing, kept fp32.
    """
    nodes = list(model.graph.node)
    producer = {o: i for i, n in enumerate(nodes) for o in n.output}
    consumers: dict[str, list[int]] = {}
    for i, n in enumerate(nodes):
        for t in n.input:
            consumers.setdefault(t, []).append(i)
    heavy = [i for i, n in enumerate(nodes) if n.op_type in HEAVY_OPS]

    def walk(start: list[int], step: Callable[[int], list[int]]) -> set[int]:
        seen, todo = set(start), list(start)
        while todo:
            for j in step(todo.pop()):
                if j not in seen:
                    seen.add(j)
                    todo.append(j)
        return seen

    downstream = walk(heavy, lambda i: [j for o in nodes[i].output for j in consumers.get(o, [])])
    upstream = walk(heavy, lambda i: [producer[t] for t in nodes[i].input if t in producer])
    trunk = downstream & upstream
    return {nodes[i].name for i in range(len(nodes)) if i not in trunk}


# --- conversions ---------------------------------------------------------------------------------------
def drop_round_trip_casts(model: onnx.ModelProto) -> int:
    """Replace Cast(fp32) of Cast(fp16) of an fp32 tensor by the tensor itself; returns how many.

    The fp16 converter casts every graph input to fp16 and back for fp32 consumers, and every fp32
    output to fp16 and back, which rounds K (fx 636.659 -> 636.5) and uv (0.5 px steps above 512 px)
    for nothing; the direct fp32 tensor is exact.
    """
    by_output = {o: n for n in model.graph.node for o in n.output}

    def cast_to(n: onnx.NodeProto) -> int | None:
        return next((a.i for a in n.attribute if a.name == "to"), None) if n.op_type == "Cast" else None

    typed = onnx.shape_inference.infer_shapes(model)
    dtype = {v.name: v.type.tensor_type.elem_type
             for v in list(typed.graph.value_info) + list(typed.graph.input) + list(typed.graph.output)}
    dtype.update({t.name: t.data_type for t in model.graph.initializer})
    replace: dict[str, str] = {}
    for n in model.graph.node:
        inner = by_output.get(n.input[0]) if n.op_type == "Cast" else None
        if cast_to(n) == onnx.TensorProto.FLOAT and inner is not None and cast_to(inner) == onnx.TensorProto.FLOAT16:
            if dtype.get(inner.input[0]) == onnx.TensorProto.FLOAT:  # not a bool or int cast to fp16
                replace[n.output[0]] = inner.input[0]
    count = len(replace)
    graph_outputs = {o.name for o in model.graph.output}
    for n in model.graph.node:
        if n.op_type == "Cast" and n.output[0] in graph_outputs and n.output[0] in replace:
            n.op_type, n.input[0] = "Identity", replace.pop(n.output[0])  # a graph output keeps its name
            del n.attribute[:]
        for i, t in enumerate(n.input):
            if t in replace:
                n.input[i] = replace[t]
    used = {t for n in model.graph.node for t in n.input} | graph_outputs
    keep = [n for n in model.graph.node if n.op_type != "Cast" or any(o in used for o in n.output)]
    del model.graph.node[:]
    model.graph.node.extend(keep)
    return count


def topological_sort(model: onnx.ModelProto) -> None:
    """Order nodes so every input is produced before use (the fp16 converter appends casts at the end)."""
    nodes = list(model.graph.node)
    produced = {o: i for i, n in enumerate(nodes) for o in n.output}
    deps = [{produced[t] for t in n.input if t in produced} for n in nodes]
    users: dict[int, list[int]] = {}
    for i, d in enumerate(deps):
        for j in d:
            users.setdefault(j, []).append(i)
    waiting = [len(d) for d in deps]
    ready = deque(i for i, w in enumerate(waiting) if w == 0)
    order: list[int] = []
    while ready:
        i = ready.popleft()
        order.append(i)
        for j in users.get(i, []):
            waiting[j] -= 1
            if waiting[j] == 0:
                ready.append(j)
    if len(order) != len(nodes):
        raise ExportError("the converted graph has a cycle")
    del model.graph.node[:]
    model.graph.node.extend(nodes[i] for i in order)


def deconvs_as_pixel_shuffle(model: onnx.ModelProto) -> int:
    """Rewrite each non-overlapping ConvTranspose (kernel == stride, no padding, group 1) as the same
    arithmetic in a form with an integer kernel: a 1x1 Conv to C_out*s*s channels, then DepthToSpace.

    y[co, s*i+a, s*j+b] = sum_ci x[ci, i, j] W[ci, co, a, b] + bias[co] is a 1x1 conv with weight
    W'[co*s*s + a*s + b, ci] followed by DepthToSpace(s, CRD). onnxruntime's CPU provider has no integer
    ConvTranspose; the pose net's six heatmap deconvs would otherwise stay fp32 (40% of its int8 time).
    Returns how many were rewritten.
    """
    from onnx import helper, numpy_helper

    inits = {t.name: t for t in model.graph.initializer}
    new_nodes, count = [], 0
    for n in model.graph.node:
        a = {x.name: helper.get_attribute_value(x) for x in n.attribute}
        k = list(a.get("kernel_shape", []))
        if (n.op_type != "ConvTranspose" or len(k) != 2 or k[0] != k[1] or list(a.get("strides", [1, 1])) != k
                or any(a.get("pads", [0])) or any(a.get("output_padding", [0])) or a.get("group", 1) != 1
                or "output_shape" in a or any(d != 1 for d in a.get("dilations", [1, 1]))
                or n.input[1] not in inits or (len(n.input) > 2 and n.input[2] not in inits)):
            new_nodes.append(n)
            continue
        s = k[0]
        w = numpy_helper.to_array(inits[n.input[1]])  # (C_in, C_out, s, s)
        cin, cout = w.shape[:2]
        w1 = np.ascontiguousarray(w.transpose(1, 2, 3, 0).reshape(cout * s * s, cin, 1, 1))
        names = [f"{n.name}_pixel_shuffle_{x}" for x in ("w", "b", "conv")]
        model.graph.initializer.append(numpy_helper.from_array(w1, names[0]))
        conv_in = [n.input[0], names[0]]
        if len(n.input) > 2 and n.input[2]:
            b = numpy_helper.to_array(inits[n.input[2]])
            model.graph.initializer.append(numpy_helper.from_array(np.repeat(b, s * s), names[1]))
            conv_in.append(names[1])
        new_nodes.append(helper.make_node("Conv", conv_in, [names[2]], name=names[2], kernel_shape=[1, 1]))
        new_nodes.append(helper.make_node("DepthToSpace", [names[2]], list(n.output), name=f"{n.name}_pixel_shuffle",
                                          blocksize=s, mode="CRD"))
        count += 1
    del model.graph.node[:]
    model.graph.node.extend(new_nodes)
    used = {t for n in model.graph.node for t in n.input}
    keep = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return count
