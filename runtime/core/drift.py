"""How far a reduced-precision (or differently computed) graph may drift from fp32, in the numbers a user sees.

Metrics on outputs of the same inputs: the SHARP keep-mask IoU for depth, joint pixels and millimetres for
pose, logits and argmax for action, scores and boxes for the detector. The bounds judge fp16/int8 variants
at export (`export.variants`) and again on the machine that runs them (`runtime.verify`). Torch-free.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from runtime.core.facts import DEFAULT_THRESHOLD, DETECTOR_CONF_THRESHOLD


@dataclass(frozen=True)
class Bound:
    """`metric` must be >= limit (kind "min") or <= limit (kind "max")."""

    metric: str
    limit: float
    kind: str

    def holds(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        return value >= self.limit if self.kind == "min" else value <= self.limit

    def describe(self) -> str:
        return f"{self.metric} {'>=' if self.kind == 'min' else '<='} {self.limit:g}"


# Worst case over the held-out frames. Depth: IoU of the SHARP keep-masks (d / max >= the default
# threshold, at the map's 384x384) of fp32 and variant maps, what the pose net actually sees. Pose, on all
# 42 joints with the fp32 depth map as input: 2 px is well under a fingertip's width at 1280x720; 20 mm
# is ~2% of a 500 mm hand depth, below the pose net's own ~30-40 mm error. Action: 0.1 in logits moves a
# softmax probability by at most ~2.5 points, and the predicted class must not change. Detector: 0.05
# in score, 4 px (of 640) in the boxes of fp32 detections.
DEPTH_BOUNDS = (Bound("mask_iou_min", 0.95, "min"),)
POSE_BOUNDS = (Bound("uv_max_px", 2.0, "max"), Bound("xyz_max_mm", 20.0, "max"))
BOUNDS: dict[str, tuple[Bound, ...]] = {
    "depth": DEPTH_BOUNDS,
    "pose": POSE_BOUNDS,
    "action": (Bound("logits_max_abs", 0.1, "max"), Bound("argmax_agreement", 1.0, "min")),
    # score = objectness x class score in [0,1]; boxes in 640x640 input pixels, over fp32 detections only
    "detector": (Bound("score_max_abs", 0.05, "max"), Bound("box_max_px", 4.0, "max")),
    "frame": DEPTH_BOUNDS + POSE_BOUNDS,
}


def keep_mask(depth: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> np.ndarray:
    """The SHARP rule per map at the map's own size: d / max(d) >= t; a map with max <= 0 keeps all."""
    d = np.asarray(depth, np.float64).reshape(-1, *np.shape(depth)[-2:])
    dmax = d.max(axis=(1, 2), keepdims=True)
    valid = dmax > 0
    return (d / np.where(valid, dmax, 1.0) >= threshold) | ~valid


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-map IoU of two boolean mask stacks; two empty masks agree fully (1.0)."""
    inter = np.logical_and(a, b).sum(axis=(1, 2))
    union = np.logical_or(a, b).sum(axis=(1, 2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def _stack(outputs: Sequence[dict[str, np.ndarray]], name: str) -> np.ndarray:
    return np.concatenate([np.asarray(o[name], np.float64) for o in outputs])


def depth_metrics(ref: Sequence[dict], got: Sequence[dict], threshold: float = DEFAULT_THRESHOLD) -> dict:
    r, g = _stack(ref, "depth"), _stack(got, "depth")
    iou = mask_iou(keep_mask(r, threshold), keep_mask(g, threshold))
    scale = np.abs(r).reshape(len(r), -1).max(axis=1)
    rel = np.abs(g - r).reshape(len(r), -1).max(axis=1) / np.maximum(scale, 1e-12)
    return {"mask_iou_min": float(iou.min()), "mask_iou_mean": float(iou.mean()),
            "depth_max_rel_diff": float(rel.max())}


def pose_metrics(ref: Sequence[dict], got: Sequence[dict]) -> dict:
    """Over all 42 joints, hand present or not (a hand's presence can flip between runs; joints are joints)."""
    duv = np.linalg.norm(_stack(got, "uv") - _stack(ref, "uv"), axis=-1)
    dxyz = np.linalg.norm(_stack(got, "xyz") - _stack(ref, "xyz"), axis=-1)
    return {
        "uv_max_px": float(duv.max()), "uv_mean_px": float(duv.mean()),
        "xyz_max_mm": float(dxyz.max()), "xyz_mean_mm": float(dxyz.mean()),
        "z_max_mm": float(np.abs(_stack(got, "z") - _stack(ref, "z")).max()),
        "handedness_max_abs": float(np.abs(_stack(got, "handedness") - _stack(ref, "handedness")).max()),
        "heatmaps_max_abs": float(np.abs(_stack(got, "heatmaps") - _stack(ref, "heatmaps")).max()),
    }


def action_metrics(ref: Sequence[dict], got: Sequence[dict]) -> dict:
    r, g = _stack(ref, "logits"), _stack(got, "logits")
    return {"logits_max_abs": float(np.abs(g - r).max()),
            "argmax_agreement": float(np.mean(r.argmax(-1) == g.argmax(-1)))}


def detector_metrics(ref: Sequence[dict], got: Sequence[dict],
                     conf_threshold: float = DETECTOR_CONF_THRESHOLD) -> dict:
    """Scores (objectness x class) over every anchor; boxes (xywh px) where fp32 scores >= the conf threshold."""
    r, g = _stack(ref, "predictions"), _stack(got, "predictions")

    def scores(p: np.ndarray) -> np.ndarray:
        return p[..., 4:5] if p.shape[-1] == 6 else p[..., 5:] * p[..., 4:5]

    sr, sg = scores(r), scores(g)
    live = sr.max(-1) >= conf_threshold
    box = np.abs(g[..., :4] - r[..., :4]).max(-1)
    return {"score_max_abs": float(np.abs(sg - sr).max()),
            "box_max_px": float(box[live].max()) if live.any() else 0.0,
            "detections_fp32": float(live.sum())}


def frame_metrics(ref: Sequence[dict], got: Sequence[dict]) -> dict:
    return {**depth_metrics(ref, got), **pose_metrics(ref, got)}


METRICS: dict[str, Callable[[Sequence[dict], Sequence[dict]], dict]] = {
    "depth": depth_metrics, "pose": pose_metrics, "action": action_metrics, "detector": detector_metrics,
    "frame": frame_metrics,
}



def bounds_from_record(record: dict) -> tuple[Bound, ...]:
    """Bounds as a manifest records them: {metric: {"limit": x, "kind": "max"|"min"}}."""
    return tuple(Bound(k, float(v["limit"]), str(v["kind"])) for k, v in record.items())
