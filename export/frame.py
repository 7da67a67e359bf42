"""The optional fused `frame` stage: depth + SHARP mask + pose in one graph (`sharp-export --frame`).

The depth network is the --depth-backend's (`runtime.stages.DEPTH_BACKENDS`, through its `networks`), at
its --depth-size: the graph's depth image and map are that size (`runtime.core.contract.frame_contract`),
and the file's facts record the backend under "depth", so the runtime feeds it as it would feed depth.onnx.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch

from export.depth import SAMPLE_SEED, depth_backend, sample_images
from export.samples import pose_inputs
from export.stage import DepthNetworks, ExportStage, float64_twin
from runtime.core.contract import frame_contract
from runtime.core.facts import depth_facts, stage_facts
from runtime.stages import DEPTH_BACKENDS, resolve
from sharp_ref.effhandegonet3d import build_effhandegonet3d
from sharp_ref.stages import FrameStage, PoseStage


def frame_inputs(batch: int, seed: int = SAMPLE_SEED, depth_images: Callable[[int, int], torch.Tensor] = sample_images
                 ) -> tuple[torch.Tensor, ...]:
    """The fused graph's inputs: `depth_images(batch, seed)` (DPT-Hybrid's 384x384 by default) and pose's."""
    image, _, K, size, threshold = pose_inputs(batch=batch, seed=seed)
    return depth_images(batch, seed), image, K, size, threshold


def build(args: argparse.Namespace) -> list[ExportStage]:
    backend, size = depth_backend(args)
    nets: DepthNetworks = resolve(DEPTH_BACKENDS[backend].networks)(args, size)
    pose_net, pose_tag = build_effhandegonet3d(getattr(args, "pose_weights", None),
                                               getattr(args, "backbone_weights", None))
    reference = FrameStage(nets.reference, PoseStage(pose_net)).eval()
    exported = FrameStage(nets.exported, PoseStage(pose_net)).eval()
    # Checked at threshold 0 (nothing masked): the depth map's fp32 rounding would otherwise flip
    # mask-boundary pixels and move pose outputs far beyond fp32 noise. The mask inside the fused
    # graph is proven in tests by feeding the fused graph's own depth output to pose.onnx.
    check = (*frame_inputs(batch=2, seed=1, depth_images=nets.sample)[:4], torch.tensor([0.0]))
    untrained = "untrained" in (nets.weights, pose_tag)
    return [
        ExportStage(
            contract=frame_contract(size),
            module=exported,
            example_inputs=frame_inputs(batch=1, depth_images=nets.sample),
            check_inputs=check,
            reference=reference,
            reference64=float64_twin(reference),
            weights="untrained" if untrained else f"depth:{nets.weights},pose:{pose_tag}",
            source=f"depth: {nets.source}; "
            f"pose: {'untrained' if pose_tag == 'untrained' else args.pose_weights}",
            extra_facts={"depth": depth_facts(backend, size), "pose": stage_facts("pose")},
        )
    ]
