"""The action stage for `sharp-export`: the Hand3DActionTransformer over one 20-frame clip."""

from __future__ import annotations

import argparse

from export.samples import action_inputs
from export.stage import ExportStage
from runtime.core.contract import ACTION
from sharp_ref.action_transformer import build_action_transformer
from sharp_ref.stages import ActionStage


def build(args: argparse.Namespace) -> list[ExportStage]:
    weights = getattr(args, "action_weights", None)
    net, tag = build_action_transformer(weights)
    return [
        ExportStage(
            contract=ACTION,
            module=ActionStage(net).eval(),
            example_inputs=action_inputs(batch=1),
            check_inputs=action_inputs(batch=3, seed=1),
            weights=tag,
            source=f"Hand3DActionTransformer checkpoint {weights.name}" if weights else "deterministic initialisation",
        )
    ]
