"""Each stage's int8-calibration and drift inputs, one function a stage (the registry's `calibration`).

Stages are fed as the runtime feeds them (`runtime.core.stage_inputs`, through `export.calibration_data`),
and a downstream stage is fed what the fp32 upstream graph of the same run makes of the same frames: pose
gets the depth graph's maps (else `calibration_data.fallback_depth`), action gets clips of frame vectors
from the pose graph's outputs (else seeded synthetic clips). Each function returns (calibration, held-out).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from export import calibration_data as Q

if TYPE_CHECKING:
    from export.variants import VariantPlan

Split = tuple[list[Q.Feeds], list[Q.Feeds]]


def depth(plan: VariantPlan, facts: dict, input_names: Sequence[str]) -> Split:
    f = plan.frames
    return Q.depth_feeds(f.calibration, facts), Q.depth_feeds(f.held_out, facts)


def pose(plan: VariantPlan, facts: dict, input_names: Sequence[str]) -> Split:
    cal, held = plan.depth_maps()
    f = plan.frames
    return (Q.pose_feeds(f.calibration, cal, plan.cam, plan.threshold, facts),
            Q.pose_feeds(f.held_out, held, plan.cam, plan.threshold, facts))


def frame(plan: VariantPlan, facts: dict, input_names: Sequence[str]) -> Split:
    """The fused graph makes its own depth: its inputs are the depth image and the pose inputs bar depth."""
    f = plan.frames
    return (Q.frame_feeds(f.calibration, plan.cam, plan.threshold, facts),
            Q.frame_feeds(f.held_out, plan.cam, plan.threshold, facts))


def action(plan: VariantPlan, facts: dict, input_names: Sequence[str]) -> Split:
    f = plan.frames
    if plan.pose_model is None:
        plan.notes.setdefault("action", []).append(
            "no fp32 pose graph in this run: action calibrated and measured on seeded synthetic clips")
        cal = Q.synthetic_action_feeds(max(len(f.calibration), 8))
        return cal, Q.synthetic_action_feeds(max(len(f.held_out), 4), seed=Q.SYNTHETIC_SEED + 1)
    outs = [Q.run_all(plan.pose_model, p) for p in pose(plan, plan.pose_facts, ())]
    return Q.action_feeds(outs[0], f.frame_size), Q.action_feeds(outs[1], f.frame_size)


def detector(plan: VariantPlan, facts: dict, input_names: Sequence[str]) -> Split:
    """The letterboxed frames, and the NMS graph's thresholds (its facts' own) when it takes them."""
    f = plan.frames
    names = tuple(input_names)
    return Q.detector_feeds(f.calibration, facts, names), Q.detector_feeds(f.held_out, facts, names)
