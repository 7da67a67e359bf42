"""The torch reference of each stage as a timed callable, for `sharp-bench --compare-torch`.

Same architecture, same inputs, eager mode, `torch.inference_mode`, the same thread count as the
onnxruntime session. Weights do not change the cost, so untrained builds are used: timing only.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch


def depth_module(facts: dict) -> torch.nn.Module:
    """The depth file's own backend (its 1.1 "backend" fact; DPT-Hybrid for 1.0 files)."""
    from runtime.core.facts import DEPTH_ANYTHING_V2_SMALL, DPT_HYBRID

    if facts.get("backend", DPT_HYBRID) == DEPTH_ANYTHING_V2_SMALL:
        from sharp_ref.depth_anything_v2 import DepthAnythingStage, build_depth_anything_v2

        return DepthAnythingStage(build_depth_anything_v2()[0])
    from sharp_ref.dpt_hybrid import DepthStage, build_dpt_hybrid

    return DepthStage(build_dpt_hybrid()[0])


def reference_module(stage: str, facts: dict) -> torch.nn.Module:
    from sharp_ref import stages as S

    if stage in ("pose", "frame"):
        from sharp_ref.effhandegonet3d import build_effhandegonet3d

        pose = S.PoseStage(build_effhandegonet3d()[0])
    if stage in ("depth", "frame"):
        depth = depth_module(facts if stage == "depth" else facts.get("depth", {}))
    if stage == "pose":
        return pose.eval()
    if stage == "depth":
        return depth.eval()
    if stage == "frame":
        return S.FrameStage(depth, pose).eval()
    if stage == "action":
        from sharp_ref.action_transformer import build_action_transformer

        return S.ActionStage(build_action_transformer()[0]).eval()
    if stage == "detector":  # the exported graph is the fused deploy model: time the same
        from sharp_ref.yolov7 import build_yolov7

        return build_yolov7(facts.get("variant", "yolov7-tiny"), int(facts.get("nc", 8))).fuse().eval()
    raise KeyError(f"no torch reference for stage {stage!r}")


def reference_call(stage: str, facts: dict, feeds: dict[str, np.ndarray], threads: int) -> Callable[[], object]:
    torch.set_num_threads(threads)
    module = reference_module(stage, facts)
    inputs = tuple(torch.from_numpy(v) for v in feeds.values())

    def call() -> object:
        with torch.inference_mode():
            return module(*inputs)

    return call
