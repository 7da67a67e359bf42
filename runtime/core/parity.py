"""What "equal within fp32 noise" means for each output, and how a bound is derived from that noise.

An output is compared field by field, each in the units that make its error meaningful: scores and
probabilities absolutely, pixel positions in pixels, box sizes relative to their size, depth relative to
the map's range, joints relative to their depth. A bound is never a fixed number: at export the torch
reference runs in float32 and float64 on the same inputs, and the ONNX graph may differ from float64 by at
most NOISE_FACTOR times torch's own float32 error (never below a floor of a few float32 ulps). The same
definitions judge the exporter's refusal, `sharp-check` on the target machine, and the tests.
Torch-free: numpy only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 1.19e-7
NOISE_FACTOR = 10.0  # ONNX fp32 may be this many times torch fp32's own distance from float64
FLOOR_ULPS = 16.0  # never ask for better than this many float32 ulps of the field's scale


@dataclass(frozen=True)
class Field:
    """One compared part of an output.

    kind: "abs" (|d|, the output's units), "range" (|d| / per-item range of the reference), "magnitude"
    (|d| / max(|ref|, floor) elementwise), "by_depth" (|d| / max(|z|, floor), z the per-joint depth of the
    `depth_from` output). `columns` selects along the last axis.
    """

    name: str
    output: str
    kind: str
    unit: str
    columns: tuple[int, int] | None = None
    floor: float = 1.0
    depth_from: str = ""


POSE_FIELDS = (
    Field("heatmaps", "heatmaps", "abs", "probability"),
    Field("handedness", "handedness", "abs", "logit"),
    Field("z", "z", "magnitude", "relative to |z| (floor 1 mm)", floor=1.0),
    Field("uv", "uv", "abs", "px"),
    Field("xyz", "xyz", "by_depth", "relative to the joint's z (floor 1 mm)", floor=1.0, depth_from="z"),
)
DEPTH_FIELDS = (Field("depth", "depth", "range", "relative to the map's range"),)
PREDICTION_FIELDS = (
    Field("predictions.centre", "predictions", "abs", "px", columns=(0, 2)),
    Field("predictions.size", "predictions", "magnitude", "relative to the size (floor 1 px)", columns=(2, 4)),
    Field("predictions.scores", "predictions", "abs", "score", columns=(4, -1)),
)
DETECTION_FIELDS = (
    Field("detections.boxes", "detections", "magnitude", "relative to the corner (floor 1 px)", columns=(1, 5)),
    Field("detections.score", "detections", "abs", "score", columns=(5, 6)),
    Field("detections.class", "detections", "abs", "class id", columns=(6, 7)),
)

# Fields the graph makes by summing a whole 128x128 heatmap (soft-argmax), mapped to the drift metric that
# judges them on an engine other than the exporter's for pose and frame files older than contract 1.2. Their
# graphs reduce the row and column marginals back to back, and OpenVINO merges the two reductions into one
# 16,384-term sum over conv-made (blocked-layout) heatmaps: measured 2e-6 of the frame width, 0.0025 px in uv
# against a 0.0016 px parity bound, on heatmaps that agree within 4e-6. Since 1.2 a Squeeze between the
# two reductions prevents the merge (sharp_ref.geometry.soft_argmax; the file says "soft_argmax":
# "marginals"), OpenVINO's uv is 1.8e-4 px off, and every fp32 engine is held to the parity bounds.
REDUCTION_FIELDS: dict[str, str] = {"uv": "uv_max_px", "xyz": "xyz_max_mm"}

FIELDS: dict[str, tuple[Field, ...]] = {
    "depth": DEPTH_FIELDS,
    "pose": POSE_FIELDS,
    "action": (Field("logits", "logits", "abs", "logit"),),
    "detector": PREDICTION_FIELDS + DETECTION_FIELDS,
    "frame": POSE_FIELDS + DEPTH_FIELDS,
}


def _select(field: Field, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if field.columns is None:
        return a
    lo, hi = field.columns
    return a[..., lo:] if hi == -1 else a[..., lo:hi]


def field_error(field: Field, got: Mapping[str, np.ndarray], ref: Mapping[str, np.ndarray]) -> float:
    """Max normalised error of one field; inf when shapes differ or values are not finite."""
    g, r = np.asarray(got[field.output]), np.asarray(ref[field.output])
    if g.shape != r.shape:
        return float("inf")
    g, r = _select(field, g), _select(field, r)
    if not r.size:
        return 0.0
    d = np.abs(g - r)
    if field.kind == "abs":
        e = d
    elif field.kind == "range":
        flat = r.reshape(r.shape[0], -1)
        span = np.maximum(flat.max(axis=1) - flat.min(axis=1), 1e-12)
        e = d.reshape(r.shape[0], -1) / span[:, None]
    elif field.kind == "magnitude":
        e = d / np.maximum(np.abs(r), field.floor)
    elif field.kind == "by_depth":
        z = np.abs(np.asarray(ref[field.depth_from], np.float64))[..., None]
        e = d / np.maximum(z, field.floor)
    else:
        raise ValueError(f"unknown field kind {field.kind!r}")
    m = float(np.max(e))
    return m if np.isfinite(m) and np.all(np.isfinite(g)) else float("inf")


def field_scale(field: Field, ref: Mapping[str, np.ndarray]) -> float:
    """The field's natural scale: 1 for normalised kinds, max |ref| for absolute ones."""
    if field.kind != "abs":
        return 1.0
    r = _select(field, np.asarray(ref[field.output]))
    return float(np.max(np.abs(r))) if r.size else 1.0


def present_fields(stage: str, outputs: Mapping[str, np.ndarray]) -> tuple[Field, ...]:
    return tuple(f for f in FIELDS[stage] if f.output in outputs and (f.depth_from in outputs or not f.depth_from))


def errors(stage: str, got: Mapping[str, np.ndarray], ref: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Every field of `stage` present in both: name -> max normalised error."""
    return {f.name: field_error(f, got, ref) for f in present_fields(stage, ref) if f.output in got}


def noise_bounds(stage: str, torch32: Mapping[str, np.ndarray], ref64: Mapping[str, np.ndarray],
                 factor: float = NOISE_FACTOR) -> tuple[dict[str, float], dict[str, float]]:
    """(noise, bound) per field: noise = torch fp32's distance from float64, bound = max(factor x noise, floor)."""
    noise, bound = {}, {}
    for f in present_fields(stage, ref64):
        n = field_error(f, torch32, ref64)
        floor = FLOOR_ULPS * EPS32 * max(field_scale(f, ref64), 1e-30)
        noise[f.name] = n
        bound[f.name] = max(factor * n, floor)
    return noise, bound


def judge(errs: Mapping[str, float], bounds: Mapping[str, float]) -> list[str]:
    """Descriptions of the fields beyond their bound (empty: all hold)."""
    return [f"{k} {errs[k]:.3g} (bound {bounds[k]:.3g})" for k in bounds
            if k in errs and not (errs[k] <= bounds[k])]
