"""Reduced-precision variants of an exported stage graph (fp16 for GPUs, static int8 for CPUs) and their
drift from the fp32 graph they are derived from.

A variant is derived in memory from the fp32 graph that passed parity, so it inherits the contract and
the metadata; what it changes is arithmetic, and that change is measured, on frames the quantizer never
saw, as the numbers a user sees (mask IoU, joint pixels and millimetres, action logits, detector scores)
and judged against stated bounds. A variant beyond them raises ExportError unless forced.

Both conversions keep the graph's own pre- and post-processing in fp32: every node before the first or
after the last Conv/MatMul/Gemm on its path (the pose graph's depth masking and ImageNet normalisation,
its soft-argmax and pinhole lifting, the depth head's final ReLU, the detector's box decoding). The
soft-argmax alone sums up to 128*128*127 ~ 2e6, far beyond fp16's 65504.
"""

from __future__ import annotations

import json
import tempfile
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from export import calibration_data as Q
from export.int8_format import DEFAULT_FORMAT, Int8Format, weights_outside_range
from export.writer import ExportError
from runtime.core.contract import META_FACTS
from runtime.core.drift import (  # noqa: F401
    BOUNDS,
    DEPTH_BOUNDS,
    METRICS,
    POSE_BOUNDS,
    Bound,
    action_metrics,
    depth_metrics,
    detector_metrics,
    frame_metrics,
    keep_mask,
    mask_iou,
    pose_metrics,
)
from runtime.core.facts import DEFAULT_THRESHOLD, DETECTOR_CONF_THRESHOLD, DETECTOR_IOU_THRESHOLD
from runtime.verify import Canary

HEAVY_OPS = frozenset({"Conv", "ConvTranspose", "MatMul", "Gemm"})

# Kept fp32 inside the fp16 trunk: normalisations and reductions accumulate or divide by small numbers
# (variance, softmax denominators) where fp16's 11-bit mantissa and 65504 range break them.
FP16_FP32_OPS = (
    "LayerNormalization", "InstanceNormalization", "GroupNormalization", "BatchNormalization", "Softmax",
    "ReduceSum", "ReduceMean", "ReduceMax", "ReduceMin", "ReduceL2", "ReduceProd", "Pow", "Sqrt", "Reciprocal",
    "Erf", "Exp", "Range", "CumSum", "TopK", "NonMaxSuppression",
)
# Not quantized: their int8 forms lose the dynamic range they exist to handle (softmax probabilities,
# normalisation statistics) or have no integer kernel on the CPU provider (a ConvTranspose not rewritten
# by deconvs_as_pixel_shuffle runs
# as float between DequantizeLinear/QuantizeLinear, slower than plain fp32), so Q/DQ would only cost.
INT8_FP32_OPS = frozenset({
    "ConvTranspose",
    "LayerNormalization", "InstanceNormalization", "GroupNormalization", "Softmax", "Div", "Sqrt", "Pow",
    "ReduceMean", "ReduceSum", "ReduceMax", "Erf", "Exp", "Where", "Gather", "GatherElements", "CumSum", "TopK",
})
# Everything else onnxruntime can quantize is quantized, elementwise ops included: a Conv runs as an
# integer kernel (QLinearConv) only when its output is quantized, i.e. when the SiLU, SE product,
# residual add or GroupNorm reshape that consumes it is quantized too. Measured on DPT-Hybrid, keeping
# the ViT residual adds, GELU or norm affines fp32 instead was slower and no closer to fp32.


# Held-out inputs kept as the file's canary (runtime.verify): one frame is enough for the heavy stages,
# a few clips for the action model whose verdict includes argmax agreement.
CANARY_SAMPLES = {"action": 4}


class VariantError(ExportError):
    """The variant could not be built or is beyond its drift bounds: nothing is written for the stage."""


@dataclass
class Drift:
    """Measured differences from fp32 on held-out frames, the bounds they were judged by, and the verdict."""

    precision: str
    metrics: dict[str, float]
    bounds: tuple[Bound, ...]
    samples: int
    forced: bool = False
    notes: list[str] = field(default_factory=list)
    kernels: dict[str, int] = field(default_factory=dict)
    canary_samples: list = field(default_factory=list)  # (feeds, fp32 outputs) re-run by sharp-check

    @property
    def failures(self) -> list[str]:
        return [f"{b.metric} = {self.metrics.get(b.metric, float('nan')):.4g} (bound {b.describe()})"
                for b in self.bounds if not b.holds(self.metrics.get(b.metric, float("nan")))]

    @property
    def within_bounds(self) -> bool:
        return not self.failures

    def as_dict(self) -> dict:
        out = {
            "reference": "fp32 graph of the same export",
            "samples": self.samples,
            "metrics": {k: round(float(v), 6) for k, v in self.metrics.items()},
            "bounds": {b.metric: {"limit": b.limit, "kind": b.kind} for b in self.bounds},
            "within_bounds": self.within_bounds,
            "accepted": self.within_bounds or self.forced,
            "forced": self.forced and not self.within_bounds,
        }
        if self.notes:
            out["notes"] = list(self.notes)
        if self.kernels:
            out["kernels"] = dict(self.kernels)
        return out


def judge(stage: str, precision: str, metrics: dict[str, float], samples: int, force: bool = False,
          notes: Sequence[str] = ()) -> Drift:
    """The verdict on measured metrics; raises VariantError when beyond bounds and not forced."""
    drift = Drift(precision=precision, metrics=dict(metrics), bounds=BOUNDS[stage], samples=samples,
                  forced=force, notes=list(notes))
    if not drift.within_bounds and not force:
        raise VariantError(
            f"{stage}: the {precision} variant drifts beyond its bounds from fp32: " + "; ".join(drift.failures)
            + " (nothing written; --force-variant writes it anyway and records the drift)"
        )
    return drift


# --- which nodes stay fp32 ---------------------------------------------------------------------------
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
        raise VariantError("the converted graph has a cycle")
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


def to_fp16(model: onnx.ModelProto) -> onnx.ModelProto:
    """fp16 weights and activations in the trunk, fp32 I/O, pre/post-processing and fragile ops."""
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    m = onnx.ModelProto()
    m.CopyFrom(model)
    name_nodes(m)
    half = convert_float_to_float16(
        m, keep_io_types=True, op_block_list=list(DEFAULT_OP_BLOCK_LIST) + list(FP16_FP32_OPS),
        node_block_list=sorted(boundary_nodes(m)),
    )
    drop_round_trip_casts(half)
    topological_sort(half)
    return half


def int8_op_types() -> list[str]:
    """Every op type onnxruntime quantizes by default, plus DepthToSpace (data movement, see above)."""
    from onnxruntime.quantization.registry import QDQRegistry, QLinearOpsRegistry

    return sorted(set(QLinearOpsRegistry) | set(QDQRegistry) | {"DepthToSpace"})


def to_int8(model: onnx.ModelProto, calibration: Sequence[Q.Feeds],
            fmt: Int8Format = DEFAULT_FORMAT) -> tuple[onnx.ModelProto, list[str]]:
    """Static QDQ int8 in `fmt` (export.int8_format): per-channel weights, activations calibrated (MinMax)
    on `calibration`; every op type onnxruntime can quantize except the graph's pre/post-processing and
    INT8_FP32_OPS.

    Returns the model and notes. The default format (u8s8-rr: u8 activations, 7-bit s8 weights) has no
    kernel on any x86-64 or ARM CPU that can saturate, unlike u8s8 with 8-bit weights, whose VPMADDUBSW
    pair sums clip on CPUs without VNNI; it runs the same fast kernels (export.int8_format).
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not calibration:
        raise VariantError("int8 needs calibration data (--calib-data)")
    qtype = {"uint8": QuantType.QUInt8, "int8": QuantType.QInt8}
    with tempfile.TemporaryDirectory(prefix="sharp-int8-") as tmp:
        src, pre, out = (Path(tmp) / f"{n}.onnx" for n in ("fp32", "pre", "int8"))
        m = onnx.ModelProto()
        m.CopyFrom(model)
        deconvs = deconvs_as_pixel_shuffle(m)
        src.write_bytes(m.SerializeToString())
        try:
            quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        except Exception as e:  # onnxruntime raises several private types
            raise VariantError(f"int8 pre-processing failed: {str(e).splitlines()[0][:200]}") from None
        prepared = onnx.load(str(pre))
        name_nodes(prepared)
        onnx.save(prepared, str(pre))
        keep = boundary_nodes(prepared)
        keep |= {n.name for n in prepared.graph.node if n.op_type in INT8_FP32_OPS}
        try:
            quantize_static(
                str(pre), str(out), Q.FeedReader(calibration), quant_format=QuantFormat.QDQ, per_channel=True,
                op_types_to_quantize=int8_op_types(),
                activation_type=qtype[fmt.activations], weight_type=qtype[fmt.weights],
                reduce_range=fmt.reduce_range, nodes_to_exclude=sorted(keep),
                calibrate_method=CalibrationMethod.MinMax,
                # explicit: the default symmetry changed between onnxruntime versions
                extra_options={"WeightSymmetric": fmt.weight_symmetric, "ActivationSymmetric": False},
            )
        except Exception as e:
            raise VariantError(f"int8 quantization failed: {str(e).splitlines()[0][:200]}") from None
        quantized = onnx.load(str(out))
    # The pre-processing stamps every opset domain its onnxruntime knows; older ones refuse some (1.17
    # refuses ai.onnx.ml 5), so keep only the domains the nodes use.
    used = {n.domain for n in quantized.graph.node} | {""}
    opsets = [o for o in quantized.opset_import if o.domain in used]
    del quantized.opset_import[:]
    quantized.opset_import.extend(opsets)
    outside = weights_outside_range(quantized, fmt)
    if outside:  # e.g. a quantizer that ignored reduce_range would bring back the saturating pairs
        import onnxruntime

        raise VariantError(f"int8 quantization (onnxruntime {onnxruntime.__version__}) left weights outside the "
                           f"{fmt.name} range {fmt.weight_range}: " + ", ".join(outside[:3])
                           + (" ..." if len(outside) > 3 else ""))
    notes = [f"static QDQ int8, format {fmt.name} ({fmt.doc}), MinMax over {len(calibration)} calibration "
             f"input(s); {len(keep)} pre/post-processing and fragile node(s) kept fp32"]
    if deconvs:
        notes.append(f"{deconvs} stride-k ConvTranspose rewritten as 1x1 Conv + DepthToSpace (same arithmetic)")
    return quantized, notes


# --- kernels actually run --------------------------------------------------------------------------------
INTEGER_KERNELS = ("QLinear", "MatMulInteger", "ConvInteger", "DynamicQuantize", "QGemm", "QAttention")


def kernel_profile(model: bytes, feeds: Q.Feeds, threads: int = 2) -> dict[str, dict[str, float]]:
    """onnxruntime's profile of one run: per executed op type, {count, us}; shows which kernels run."""
    import json
    import os

    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    with tempfile.TemporaryDirectory(prefix="sharp-prof-") as tmp:
        so.enable_profiling = True
        so.profile_file_prefix = os.path.join(tmp, "prof")
        sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
        sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    table: dict[str, dict[str, float]] = {}
    for e in events:
        args = e.get("args", {})
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time") and "op_name" in args:
            row = table.setdefault(args["op_name"], {"count": 0, "us": 0.0})
            row["count"] += 1
            row["us"] += float(e.get("dur", 0))
    return table


def integer_kernel_counts(profile: dict[str, dict[str, float]]) -> dict[str, int]:
    """Executed op types and counts, plus the share of kernel time spent in integer kernels."""
    counts = {op: int(v["count"]) for op, v in sorted(profile.items())}
    total = sum(v["us"] for v in profile.values()) or 1.0
    integer = sum(v["us"] for op, v in profile.items() if op.startswith(INTEGER_KERNELS))
    counts["integer_time_percent"] = int(round(100 * integer / total))
    return counts


# --- one stage ---------------------------------------------------------------------------------------------
CONVERTERS = ("fp16", "int8")


def derive(model: onnx.ModelProto, stage: str, precision: str, calibration: Sequence[Q.Feeds],
           drift_feeds: Sequence[Q.Feeds], reference: Sequence[dict] | None = None, force: bool = False,
           convert: Callable[[onnx.ModelProto], onnx.ModelProto] | None = None,
           int8_format: Int8Format = DEFAULT_FORMAT) -> tuple[onnx.ModelProto, Drift]:
    """fp32 graph -> (variant graph, drift). `reference`: the fp32 outputs on `drift_feeds` if known.

    `int8_format` picks the int8 encoding (export.int8_format). `convert` replaces the built-in conversion
    (tests use it to build a deliberately broken variant).
    Raises VariantError when the variant is beyond its bounds and not forced.
    """
    if stage not in BOUNDS:
        raise VariantError(f"{stage}: no drift measure is defined for this stage; export it as fp32")
    notes: list[str] = []
    if convert is not None:
        variant = convert(model)
    elif precision == "fp16":
        variant = to_fp16(model)
        notes.append("fp16 trunk, fp32 I/O, pre/post-processing and " + ", ".join(FP16_FP32_OPS[:6]) + ", ...; "
                     "drift measured on onnxruntime CPU")
    elif precision == "int8":
        variant, notes = to_int8(model, calibration, int8_format)
    else:
        raise VariantError(f"unknown precision {precision!r}; choose from {', '.join(CONVERTERS)}")
    data = variant.SerializeToString()
    try:
        got = Q.run_all(data, drift_feeds)
    except Exception as e:
        raise VariantError(f"{stage}: onnxruntime cannot run the {precision} variant: "
                           f"{str(e).strip().splitlines()[0][:200]}") from None
    ref = reference if reference is not None else Q.run_all(model.SerializeToString(), drift_feeds)
    drift = judge(stage, precision, METRICS[stage](ref, got), len(drift_feeds), force, notes)
    n = CANARY_SAMPLES.get(stage, 1)
    drift.canary_samples = [(dict(f), dict(r)) for f, r in zip(drift_feeds[:n], ref[:n])]
    if precision == "int8":
        drift.kernels = integer_kernel_counts(kernel_profile(data, drift_feeds[0]))
    return variant, drift


# --- a whole export run --------------------------------------------------------------------------------
@dataclass(frozen=True)
class DerivedVariant:
    """What the writer stamps and writes in place of the fp32 graph."""

    model: onnx.ModelProto
    precision: str
    drift: dict
    canary: Canary | None = None
    metadata: dict[str, str] = field(default_factory=dict)  # extra ONNX metadata_props (contract 1.1 keys)
    manifest: dict = field(default_factory=dict)  # extra manifest entry fields


def validation_record(precision: str, int8_format: Int8Format) -> tuple[dict[str, str], dict]:
    """(ONNX metadata, manifest fields) naming the CPU a variant's drift was measured on and its int8 format.

    sharp-run compares the recorded ISA features with the running CPU's (runtime.validated_cpu).
    """
    import onnxruntime

    from runtime.core import contract as C
    from runtime.core.cpu import cpu_info

    cpu = {**cpu_info(), "onnxruntime": onnxruntime.__version__}  # int8 kernels differ between ORT versions too
    manifest: dict = {"validated_cpu": cpu}
    if precision == "int8":
        manifest["int8_format"] = int8_format.describe()
    keys = {"validated_cpu": C.META_VALIDATED_CPU, "int8_format": C.META_INT8_FORMAT}
    return {keys[k]: C.encode(v) for k, v in manifest.items()}, manifest


def model_facts(model: onnx.ModelProto | bytes | Path) -> dict:
    """A sharp-edge graph's `sharp.facts` metadata (empty when it has none)."""
    if not isinstance(model, onnx.ModelProto):
        model = onnx.load_from_string(model) if isinstance(model, bytes) else onnx.load(str(model))
    meta = {p.key: p.value for p in model.metadata_props}
    return json.loads(meta.get(META_FACTS, "{}"))


class VariantPlan:
    """Derives every stage of one `sharp-export` run at one precision, from the same sampled frames.

    Stages are fed as the runtime feeds them: pose gets the fp32 depth graph's maps of the same frames
    (from this run, else `depth_model`, else `quant_data.fallback_depth`), action gets clips of frame
    vectors from the fp32 pose graph's outputs (else seeded synthetic clips). The fp32 graphs of this
    run are kept in memory for that, so export depth before pose before action.
    """

    def __init__(self, precision: str, frames: Q.CalibrationFrames | None, cam=None,
                 threshold: float = DEFAULT_THRESHOLD, force: bool = False, depth_model: Path | None = None,
                 log: Callable[[str], None] = print, int8_format: Int8Format = DEFAULT_FORMAT) -> None:
        if precision not in CONVERTERS:
            raise VariantError(f"unknown precision {precision!r}; choose from {', '.join(CONVERTERS)}")
        if frames is None:
            raise VariantError(f"a {precision} variant needs frames to measure its drift (--calib-data)")
        self.precision = precision
        self.int8_format = int8_format
        self.frames = frames
        self.cam = cam if cam is not None else Q.camera(None, frames.frame_size)
        self.threshold = threshold
        self.force = force
        self.log = log
        self.depth_model: bytes | Path | None = depth_model
        self.depth_facts: dict | None = None  # the depth graph's facts: its input size and resize rule
        self.pose_model: bytes | None = None
        self._depth_maps: tuple[list, list] | None = None
        self.notes: dict[str, list[str]] = {}

    # feeds per stage, (calibration, held-out)
    def _depth_outputs(self) -> tuple[list, list]:
        if self._depth_maps is None:
            f = self.frames
            if self.depth_model is None:
                self._depth_maps = ([Q.fallback_depth(x) for x in f.calibration],
                                    [Q.fallback_depth(x) for x in f.held_out])
                self.notes.setdefault("pose", []).append(
                    "no fp32 depth graph in this run: pose fed the frames' grey levels as a stand-in depth")
            else:
                if self.depth_facts is None:
                    self.depth_facts = model_facts(self.depth_model)
                self._depth_maps = tuple(  # type: ignore[assignment]
                    [o["depth"] for o in Q.run_all(self.depth_model, Q.depth_feeds(part, self.depth_facts))]
                    for part in (f.calibration, f.held_out))
        return self._depth_maps

    def _pose_feeds(self) -> tuple[list, list]:
        cal, held = self._depth_outputs()
        f = self.frames
        return (Q.pose_feeds(f.calibration, cal, self.cam, self.threshold),
                Q.pose_feeds(f.held_out, held, self.cam, self.threshold))

    def feeds(self, stage: str, input_names: Sequence[str]) -> tuple[list[Q.Feeds], list[Q.Feeds]]:
        f = self.frames
        if stage == "depth":
            return Q.depth_feeds(f.calibration, self.depth_facts), Q.depth_feeds(f.held_out, self.depth_facts)
        if stage == "pose":
            return self._pose_feeds()
        if stage == "frame":  # the fused graph makes its own depth: its inputs are the pose ones bar depth
            def fused(frames: list[np.ndarray]) -> list[Q.Feeds]:
                pose = Q.pose_feeds(frames, [np.zeros((1, 1, 1, 1), np.float32)] * len(frames), self.cam,
                                    self.threshold)
                return [{"image_depth": d["image"], **{k: v for k, v in p.items() if k != "depth"}}
                        for d, p in zip(Q.depth_feeds(frames), pose)]

            return fused(f.calibration), fused(f.held_out)
        if stage == "action":
            if self.pose_model is None:
                self.notes.setdefault("action", []).append(
                    "no fp32 pose graph in this run: action calibrated and measured on seeded synthetic clips")
                cal = Q.synthetic_action_feeds(max(len(f.calibration), 8))
                return cal, Q.synthetic_action_feeds(max(len(f.held_out), 4), seed=Q.SYNTHETIC_SEED + 1)
            outs = [Q.run_all(self.pose_model, p) for p in self._pose_feeds()]
            return (Q.action_feeds(outs[0], f.frame_size), Q.action_feeds(outs[1], f.frame_size))
        if stage == "detector":
            cal, held = Q.detector_feeds(f.calibration), Q.detector_feeds(f.held_out)
            extra = {}
            if "conf_threshold" in input_names:
                extra = {"conf_threshold": np.array([DETECTOR_CONF_THRESHOLD], np.float32),
                         "iou_threshold": np.array([DETECTOR_IOU_THRESHOLD], np.float32)}
            return [{**x, **extra} for x in cal], [{**x, **extra} for x in held]
        raise VariantError(f"{stage}: no calibration feeds are defined for this stage; export it as fp32")

    def __call__(self, model: onnx.ModelProto, stage: str, input_names: Sequence[str]) -> DerivedVariant:
        """The variant of one stage's fp32 graph; raises VariantError when rejected."""
        data = model.SerializeToString()
        if stage == "depth":
            self.depth_model, self._depth_maps, self.depth_facts = data, None, model_facts(model)
        elif stage == "pose":
            self.pose_model = data
        calibration, held = self.feeds(stage, input_names)
        variant, drift = derive(model, stage, self.precision, calibration, held, force=self.force,
                                int8_format=self.int8_format)
        drift.notes.extend(self.notes.get(stage, []))
        d = drift.as_dict()
        shown = ", ".join(f"{b.metric} {drift.metrics[b.metric]:.4g}" for b in drift.bounds)
        self.log(f"{stage}: {self.precision} drift from fp32 on {drift.samples} held-out input(s): {shown}"
                 + ("" if drift.within_bounds else " -- BEYOND BOUNDS, written because --force-variant"))
        canary = Canary(kind="drift", samples=drift.canary_samples,
                        bounds={b.metric: {"limit": b.limit, "kind": b.kind} for b in drift.bounds})
        metadata, manifest = validation_record(self.precision, self.int8_format)
        return DerivedVariant(model=variant, precision=self.precision, drift=d, canary=canary, metadata=metadata,
                              manifest=manifest)
