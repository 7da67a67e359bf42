"""The two reduced-precision conversions of an fp32 stage graph: fp16 (GPUs) and static QDQ int8 (CPUs),
and the kernel profile that shows which int8 nodes really run as integer kernels.

Both keep the graph's own pre- and post-processing in fp32 (`export.graph_surgery.boundary_nodes`).
The soft-argmax alone sums up to 128*128*127 ~ 2e6, far beyond fp16's 65504.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path

import onnx

from export import calibration_data as Q
from export.graph_surgery import (
    boundary_nodes,
    deconvs_as_pixel_shuffle,
    drop_round_trip_casts,
    name_nodes,
    topological_sort,
)
from export.int8_format import DEFAULT_FORMAT, Int8Format, weights_outside_range
from export.writer import ExportError


class VariantError(ExportError):
    """The variant could not be built or is beyond its drift bounds: nothing is written for the stage."""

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
    import os

    from runtime.core.ort_session import ort_session

    with tempfile.TemporaryDirectory(prefix="sharp-prof-") as tmp:
        sess = ort_session(model, threads, profile_prefix=os.path.join(tmp, "prof"))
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
