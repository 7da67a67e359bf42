"""Each stage's graph inputs built from a frame, in one place, from the file's own facts.

The runtime's model classes, int8 calibration and drift (`export.calibration_data`), the ONNX evaluation
(`sharp_ref.training.evaluate`), the benchmark feeds and the torch reference pipeline all call these, so
a stage is fed the same numbers wherever it runs: the resize rule and input size come from the graph's
`sharp.facts` (machine-readable "input_size" and "resample"), never from a caller's own copy.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from runtime.core import detection
from runtime.core.contract import RuntimeModelError
from runtime.core.facts import (
    DEFAULT_THRESHOLD,
    DEPTH_INPUT_SIZE,
    DEPTH_RESAMPLE,
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_INPUT_SIZE,
    DETECTOR_IOU_THRESHOLD,
    LEGACY_RESAMPLE,
    LETTERBOX_PAD_VALUE,
    POSE_INPUT_SIZE,
    RESAMPLE_RULES,
    stage_facts,
)
from runtime.core.nms import float32_threshold
from runtime.core.resize import preprocess_depth

Feeds = dict[str, np.ndarray]


def resample_rule(facts: Mapping, where: str = "model") -> str:
    """The resize a file says its net was fed, from its facts' machine-readable "resample" key (depth 1.1,
    pose and detector 1.2): Pillow's antialiased BILINEAR or BICUBIC, or cv2.INTER_LINEAR. A file without
    the key is read by its exact "resize" text: the authors' PIL depth rule, else cv2.INTER_LINEAR (their
    pose input, YOLOv7's letterbox)."""
    rule = facts.get("resample")
    if rule is None:
        return LEGACY_RESAMPLE.get(str(facts.get("resize", "")), "cv2_linear")
    if rule not in RESAMPLE_RULES:
        raise RuntimeModelError(f"{where}: resample rule {rule!r} is not one of {', '.join(RESAMPLE_RULES)}; "
                                "update sharp-edge")
    return rule


def input_size(facts: Mapping, default: int) -> tuple[int, int]:
    """(w, h) of a graph's image input from its facts' "input_size" [h, w]; `default` square when absent."""
    if "input_size" not in facts:
        return default, default
    h, w = (int(v) for v in facts["input_size"])
    return w, h


def depth_input(facts: Mapping | None) -> tuple[tuple[int, int], str]:
    """(w, h) and resize rule of a depth graph's input; DPT-Hybrid's own when the facts give no size."""
    if not facts or "input_size" not in facts:
        return (DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE), DEPTH_RESAMPLE
    return input_size(facts, DEPTH_INPUT_SIZE), resample_rule(facts)


def unit_chw(frame_rgb: np.ndarray, size_wh: tuple[int, int], resample: str) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (1,3,h,w) float32 in [0,1], squashed to `size_wh` (no aspect kept)."""
    return preprocess_depth(frame_rgb, size_wh, resample=resample)[None]  # type: ignore[arg-type]


def camera_inputs(K: np.ndarray, frame_size: tuple[int, int]) -> Feeds:
    """`K` (1,3,3) and `image_size` (1,2) = (W, H) of the original frame."""
    return {
        "K": np.asarray(K, np.float32).reshape(1, 3, 3),
        "image_size": np.array([[frame_size[0], frame_size[1]]], np.float32),
    }


def threshold_input(threshold: float) -> np.ndarray:
    return np.array([threshold], np.float32)


# --- one builder a stage ----------------------------------------------------------------------------
def depth_inputs(frame_rgb: np.ndarray, facts: Mapping | None = None) -> Feeds:
    """depth.onnx `image`: the frame squashed to the file's size with its resize rule (any backend)."""
    size, rule = depth_input(facts)
    return {"image": unit_chw(frame_rgb, size, rule)}


def pose_image(frame_rgb: np.ndarray, facts: Mapping | None = None) -> np.ndarray:
    """pose.onnx `image`: the frame squashed to the pose input (512x512, cv2.INTER_LINEAR), (1,3,h,w)."""
    facts = stage_facts("pose") if facts is None else facts
    return unit_chw(frame_rgb, input_size(facts, POSE_INPUT_SIZE), resample_rule(facts))


def pose_inputs(frame_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, threshold: float = DEFAULT_THRESHOLD,
                facts: Mapping | None = None) -> Feeds:
    """pose.onnx inputs: the frame at the pose size, the raw depth map (1,1,h,w) at any size, the camera
    of the original frame and the mask threshold (the graph masks, normalises and lifts)."""
    h, w = frame_rgb.shape[:2]
    d = np.asarray(depth, np.float32)
    return {
        "image": pose_image(frame_rgb, facts),
        "depth": d.reshape(1, 1, *d.shape[-2:]),
        **camera_inputs(K, (w, h)),
        "threshold": threshold_input(threshold),
    }


def frame_inputs(frame_rgb: np.ndarray, K: np.ndarray, threshold: float = DEFAULT_THRESHOLD,
                 facts: Mapping | None = None) -> Feeds:
    """frame.onnx inputs: the depth image and the pose inputs bar the depth map (the graph makes it)."""
    facts = stage_facts("frame") if facts is None else facts
    pose = pose_inputs(frame_rgb, np.zeros((1, 1, 1, 1), np.float32), K, threshold, facts.get("pose"))
    del pose["depth"]
    return {"image_depth": depth_inputs(frame_rgb, facts.get("depth"))["image"], **pose}


def detector_inputs(frame_rgb: np.ndarray, facts: Mapping | None = None, graph_inputs: tuple[str, ...] = ("images",)):
    """detector.onnx `images` (the letterboxed frame, RGB / 255) and the letterbox that maps boxes back;
    the NMS graph's `conf_threshold` / `iou_threshold` too when `graph_inputs` names them."""
    facts = facts or {}
    size = input_size(facts, DETECTOR_INPUT_SIZE)[0]
    image, box = detection.letterbox(frame_rgb, size, int(facts.get("letterbox_pad_value", LETTERBOX_PAD_VALUE)),
                                     resample=resample_rule(facts))
    feeds = {"images": detection.to_input(image)}
    if "conf_threshold" in graph_inputs:
        feeds["conf_threshold"] = threshold_input(float(facts.get("conf_threshold", DETECTOR_CONF_THRESHOLD)))
    if "iou_threshold" in graph_inputs:
        feeds["iou_threshold"] = np.array(
            [float32_threshold(float(facts.get("iou_threshold", DETECTOR_IOU_THRESHOLD)))], np.float32)
    return feeds, box


def action_inputs(clip: np.ndarray) -> Feeds:
    """action.onnx `frames`: one clip of frame vectors (clip_length, frame_vector_length) as a batch of 1."""
    return {"frames": np.asarray(clip, np.float32)[None]}
