"""The optional fused `frame` stage: depth + SHARP mask + pose in one graph (`sharp-export --frame`)."""

from __future__ import annotations

import argparse
import copy

import torch

from export.depth import sample_images
from export.samples import pose_inputs
from export.stage import ExportStage, float64_twin
from runtime.core.contract import FRAME
from sharp_ref.dpt_hybrid import DepthStage, build_dpt_hybrid, fold_weight_standardisation
from sharp_ref.effhandegonet3d import build_effhandegonet3d
from sharp_ref.stages import FrameStage, PoseStage


def frame_inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    image, _, K, size, threshold = pose_inputs(batch=batch, seed=seed)
    return sample_images(batch, seed), image, K, size, threshold


def build(args: argparse.Namespace) -> list[ExportStage]:
    depth_net, depth_tag = build_dpt_hybrid(getattr(args, "depth_weights", None))
    pose_net, pose_tag = build_effhandegonet3d(getattr(args, "pose_weights", None),
                                               getattr(args, "backbone_weights", None))
    reference = FrameStage(DepthStage(depth_net), PoseStage(pose_net)).eval()
    folded = DepthStage(copy.deepcopy(depth_net)).eval()
    fold_weight_standardisation(folded)
    exported = FrameStage(folded, PoseStage(pose_net)).eval()
    # Checked at threshold 0 (nothing masked): the depth map's fp32 rounding would otherwise flip
    # mask-boundary pixels and move pose outputs far beyond fp32 noise. The mask inside the fused
    # graph is proven in tests by feeding the fused graph's own depth output to pose.onnx.
    check = (*frame_inputs(batch=2, seed=1)[:4], torch.tensor([0.0]))
    untrained = "untrained" in (depth_tag, pose_tag)
    return [
        ExportStage(
            contract=FRAME,
            module=exported,
            example_inputs=frame_inputs(batch=1),
            check_inputs=check,
            reference=reference,
            reference64=float64_twin(reference),
            weights="untrained" if untrained else f"depth:{depth_tag},pose:{pose_tag}",
            source=f"depth: {'untrained' if depth_tag == 'untrained' else args.depth_weights}; "
            f"pose: {'untrained' if pose_tag == 'untrained' else args.pose_weights}",
        )
    ]
