"""The pose stage for `sharp-export`: EffHandEgoNet3D with masking and lifting in the graph."""

from __future__ import annotations

import argparse

from export.samples import pose_inputs
from export.stage import ExportStage
from runtime.contract import POSE
from sharp_ref.effhandegonet3d import build_effhandegonet3d
from sharp_ref.stages import PoseStage

# fp32 noise bounds (sharp_models.md section 6): (atol, rtol); uv in pixels, z and xyz in mm. xyz inherits
# the uv bound: X = (u - cx) / fx * z moves by 2e-3 px / 600 px * 1000 mm ~ 3e-3 mm at most.
TOLERANCES = {"heatmaps": 1e-5, "handedness": (1e-5, 1e-5), "z": (1e-4, 1e-5), "uv": 2e-3, "xyz": (3e-3, 1e-5)}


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
            example_inputs=pose_inputs(batch=1, depth_hw=(384, 384)),
            check_inputs=pose_inputs(batch=2, depth_hw=(360, 640), seed=1),
            tolerances=TOLERANCES,
            weights=tag,
            source=source,
        )
    ]
