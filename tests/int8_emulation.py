"""A numpy emulation of VPMADDUBSW's saturating pair sums over a QDQ graph's real integer operands.

On x86-64 without VNNI, onnxruntime's u8 x s8 kernels add two adjacent products of the reduction axis
into a signed 16-bit lane with saturation (VPMADDUBSW), then widen. This module takes a variant written
by export.precision.to_int8, runs it once to capture the integer activations that reach each Conv,
MatMul and Gemm (the QuantizeLinear outputs), pairs them with the layer's integer weights, and counts the
pairs whose exact sum lies outside [-32768, 32767]: the sums such a CPU would clip. It needs no such
CPU: the count is arithmetic on the real operands, the same on every machine.

Pairs are adjacent along the reduction axis in the order MLAS packs it (NHWC convolutions: kernel row,
kernel column, input channel; MatMul/Gemm: K). Depthwise convolutions are skipped: MLAS widens both
operands to int16 there, as it does for every u8 x u8 layer. Large convolutions are sampled at `positions` output locations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import onnx
from onnx import numpy_helper

INT16_MIN, INT16_MAX = -32768, 32767


@dataclass
class LayerPairs:
    """One layer's pair statistics."""

    name: str
    op: str
    pairs: int
    saturated: int
    worst: int  # largest |pair sum| met
    outputs: int
    outputs_hit: int  # output values with at least one clipped pair
    max_error: float  # largest |clipped - exact| accumulator difference, in integer units


@dataclass
class SaturationReport:
    layers: list[LayerPairs] = field(default_factory=list)

    @property
    def pairs(self) -> int:
        return sum(x.pairs for x in self.layers)

    @property
    def saturated(self) -> int:
        return sum(x.saturated for x in self.layers)

    @property
    def worst(self) -> int:
        return max((x.worst for x in self.layers), default=0)

    @property
    def layers_hit(self) -> int:
        return sum(1 for x in self.layers if x.saturated)

    def summary(self) -> dict:
        return {"layers": len(self.layers), "layers_hit": self.layers_hit, "pairs": self.pairs,
                "saturated": self.saturated, "saturated_fraction": self.saturated / max(self.pairs, 1),
                "worst_pair_sum": self.worst,
                "outputs_hit_fraction": sum(x.outputs_hit for x in self.layers) / max(sum(x.outputs for x in self.layers), 1)}


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def integer_operands(model: onnx.ModelProto) -> list[tuple[onnx.NodeProto, str, np.ndarray, int, int]]:
    """(heavy node, its integer activation tensor's name, integer weights, shift to u8, activation zero point).

    The shift is +128 for int8 activations: onnxruntime runs them as uint8 on x86 (QDQS8ToU8Transformer).
    """
    by_output = {o: n for n in model.graph.node for o in n.output}
    inits = {t.name: t for t in model.graph.initializer}
    found = []
    for n in model.graph.node:
        if n.op_type not in ("Conv", "MatMul", "Gemm") or len(n.input) < 2:
            continue
        dq_a, dq_w = by_output.get(n.input[0]), by_output.get(n.input[1])
        if dq_a is None or dq_w is None or dq_a.op_type != "DequantizeLinear" or dq_w.op_type != "DequantizeLinear":
            continue
        q_a = by_output.get(dq_a.input[0])
        if q_a is None or q_a.op_type != "QuantizeLinear" or dq_w.input[0] not in inits:
            continue
        w = numpy_helper.to_array(inits[dq_w.input[0]])
        if w.dtype != np.int8:
            continue  # u8 weights: MLAS widens both operands to int16 (VPMADDWD), no 16-bit pair sums
        if n.op_type == "Conv" and _attrs(n).get("group", 1) > 1 and w.shape[1] == 1:
            continue  # depthwise: MLAS widens to int16, no pair sums
        zp_name = q_a.input[2] if len(q_a.input) > 2 else ""
        zp = numpy_helper.to_array(inits[zp_name]) if zp_name in inits else np.array(0, np.uint8)
        found.append((n, q_a.output[0], w, 128 if zp.dtype == np.int8 else 0, int(zp)))
    return found


def capture(model: onnx.ModelProto, names: list[str], feeds: dict) -> dict[str, np.ndarray]:
    """Run `model` with the named intermediate tensors exposed as outputs (no graph rewrites)."""
    from runtime.core.ort_session import ort_session

    m = onnx.ModelProto()
    m.CopyFrom(model)
    have = {o.name for o in m.graph.output}
    for name in names:
        if name not in have:
            m.graph.output.append(onnx.ValueInfoProto(name=name))
    sess = ort_session(m.SerializeToString(), optimization="disable")
    return dict(zip(names, sess.run(names, feeds)))


def _conv_rows(x: np.ndarray, zero: int, node: onnx.NodeProto, w: np.ndarray, positions: int,
               rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per group: (patches (P, kh*kw*cin_g) in NHWC order, weights (cout_g, kh*kw*cin_g)).

    `zero` is the activation's zero point (in u8 terms): the integer a padded 0.0 is.
    """
    a = _attrs(node)
    group = a.get("group", 1)
    kh, kw = w.shape[2:]
    sh, sw = a.get("strides", [1, 1])
    dh, dw = a.get("dilations", [1, 1])
    pads = a.get("pads", [0, 0, 0, 0])
    x = x[0]  # (C, H, W), one image
    xp = np.pad(x, ((0, 0), (pads[0], pads[2]), (pads[1], pads[3])), constant_values=zero)
    out_h = (xp.shape[1] - dh * (kh - 1) - 1) // sh + 1
    out_w = (xp.shape[2] - dw * (kw - 1) - 1) // sw + 1
    total = out_h * out_w
    pick = rng.choice(total, size=min(positions, total), replace=False)
    oy, ox = np.divmod(pick, out_w)
    cin_g, cout_g = w.shape[1], w.shape[0] // group
    rows = []
    for g in range(group):
        xs = xp[g * cin_g:(g + 1) * cin_g]
        taps = [xs[:, oy * sh + i * dh, ox * sw + j * dw] for i in range(kh) for j in range(kw)]  # each (cin, P)
        patches = np.stack(taps, 0).transpose(2, 0, 1).reshape(len(pick), -1)  # (P, kh*kw*cin)
        wg = w[g * cout_g:(g + 1) * cout_g].transpose(0, 2, 3, 1).reshape(cout_g, -1)
        rows.append((patches, wg))
    return rows


def pair_stats(name: str, op: str, a_u8: np.ndarray, w: np.ndarray, budget: int = 1 << 23) -> LayerPairs:
    """a_u8 (P, K) unsigned activations, w (N, K) signed weights: adjacent-pair sums in int64, clipped count."""
    a = a_u8.astype(np.int64)
    b = w.astype(np.int64)
    if a.shape[1] % 2:
        a = np.pad(a, ((0, 0), (0, 1)))
        b = np.pad(b, ((0, 0), (0, 1)))
    a2 = a.reshape(a.shape[0], -1, 2)
    b2 = b.reshape(b.shape[0], -1, 2)
    step = max(1, budget // max(a2.shape[0] * a2.shape[1], 1))
    stats = LayerPairs(name=name, op=op, pairs=0, saturated=0, worst=0, outputs=0, outputs_hit=0, max_error=0.0)
    for n0 in range(0, b2.shape[0], step):
        sums = np.einsum("pkt,nkt->pnk", a2, b2[n0:n0 + step])  # (P, n, K/2): each pair's exact sum
        clipped = np.clip(sums, INT16_MIN, INT16_MAX)
        hit = sums != clipped
        stats.pairs += sums.size
        stats.saturated += int(hit.sum())
        stats.worst = max(stats.worst, int(np.abs(sums).max()))
        stats.outputs += hit.shape[0] * hit.shape[1]
        stats.outputs_hit += int(hit.any(-1).sum())
        stats.max_error = max(stats.max_error, float(np.abs((clipped - sums).sum(-1)).max()))
    return stats


def saturation_report(model: onnx.ModelProto, feeds: dict, positions: int = 256, seed: int = 0) -> SaturationReport:
    """Pair statistics of every integer Conv/MatMul/Gemm of a QDQ `model` on one input `feeds`."""
    rng = np.random.default_rng(seed)
    layers = integer_operands(model)
    acts = capture(model, sorted({layer[1] for layer in layers}), feeds)
    report = SaturationReport()
    for node, name, w, shift, zero in layers:
        x = acts[name].astype(np.int64) + shift
        if node.op_type == "Conv":
            for patches, wg in _conv_rows(x, zero + shift, node, w, positions, rng):
                report.layers.append(pair_stats(node.name, "Conv", patches, wg))
            continue
        a = _attrs(node)
        if node.op_type == "Gemm":
            x = x.T if a.get("transA", 0) else x
            wk = w if a.get("transB", 0) else w.T  # (N, K)
        elif w.ndim == 2:
            wk = w.T  # (K, N) -> (N, K)
        else:
            continue  # batched constant weights: not met in our graphs
        rows = x.reshape(-1, x.shape[-1])
        if len(rows) > positions:
            rows = rows[rng.choice(len(rows), size=positions, replace=False)]
        report.layers.append(pair_stats(node.name, node.op_type, rows, wk))
    return report
