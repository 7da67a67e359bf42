"""The pose stage for `sharp-export`: EffHandEgoNet3D with masking and lifting in the graph."""

from __future__ import annotations

import argparse

from export.samples import pose_inputs
from export.stage import ExportStage
from runtime.core.contract import POSE
from runtime.core.facts import DEPTH_INPUT_SIZE
from sharp_ref.effhandegonet3d import build_effhandegonet3d
from sharp_ref.stages import PoseStage


def build(args: argparse.Namespace) -> list[ExportStage]:
    weights = getattr(args, "pose_weights", None)
    net, tag = build_effhandegonet3d(weights, getattr(args, "backbone_weights", None))
    if weights is not None:
        source = f"EffHandEgoNet3D checkpoint {weights.name}"
    elif getattr(args, "backbone_weights", None) is not None:
        source = f"deterministic initialisation, trunk from {args.backbone_weights.name}"
    else:
        source = "deterministic initialisation"
    return [
        ExportStage(
            contract=POSE,
            module=PoseStage(net).eval(),
            example_inputs=pose_inputs(batch=1, depth_hw=(DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE)),
            check_inputs=pose_inputs(batch=2, depth_hw=(360, 640), seed=1),
            weights=tag,
            source=source,
        )
    ]
