"""One small class per stage: a checked session plus the pre- and post-processing around it.

Every constant (input sizes, threshold, class names, clip length) is read from the file's `sharp.facts`
metadata, so a model exported with other values runs correctly without a runtime change. Normalisation,
masking and lifting live inside the graphs; the runtime only resizes frames and reads outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from runtime.session import RuntimeModelError, StageSession


def to_unit_chw(frame_rgb: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (1,3,h,w) float32 in [0,1], squashed with cv2.INTER_LINEAR (no aspect kept).

    The same rule as `runtime.depth_preprocess.preprocess_depth`, at a size taken from the metadata.
    """
    resized = cv2.resize(frame_rgb, tuple(int(v) for v in size_wh), interpolation=cv2.INTER_LINEAR)
    return (np.ascontiguousarray(resized.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0))[None]


def _size_fact(stage: StageSession, facts: dict, key: str = "input_size") -> tuple[int, int]:
    """(w, h) from facts [h, w], checked against the session's fixed input shape."""
    try:
        h, w = (int(v) for v in facts[key])
    except (KeyError, TypeError, ValueError):
        raise RuntimeModelError(f"{stage.path.name}: metadata facts lack a valid {key!r}") from None
    return w, h


def _fact(stage: StageSession, facts: dict, key: str):
    if key not in facts:
        raise RuntimeModelError(f"{stage.path.name}: metadata facts lack {key!r}")
    return facts[key]


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


@dataclass
class Hands:
    """Both hands of one frame: left = joints 0..20, right = 21..41."""

    presence: np.ndarray  # (2,) softmax probability that each hand is present
    present: np.ndarray  # (2,) bool, argmax == present
    uv: np.ndarray  # (42,2) original-frame pixels
    z_mm: np.ndarray  # (42,)
    xyz_mm: np.ndarray  # (42,3) camera space
    depth: np.ndarray | None = None  # the raw depth map the mask came from (fused graph / depth stage)


def hands_from_outputs(out: dict[str, np.ndarray]) -> Hands:
    logits = out["handedness"][0].astype(np.float64)  # (2 hands, 2: absent, present)
    return Hands(
        presence=softmax(logits)[:, 1].astype(np.float32),
        present=np.argmax(logits, axis=-1) == 1,
        uv=out["uv"][0],
        z_mm=out["z"][0],
        xyz_mm=out["xyz"][0],
        depth=out["depth"][0] if "depth" in out else None,
    )


class DepthModel:
    """DPT-Hybrid: a frame -> (1,1,h,w) relative inverse depth, as the pose graph takes it."""

    def __init__(self, stage: StageSession) -> None:
        self.stage = stage
        self.size = _size_fact(stage, stage.facts)
        self.default_threshold = float(stage.facts.get("default_threshold", float("nan")))

    def __call__(self, frame_rgb: np.ndarray) -> np.ndarray:
        depth = self.stage.run({"image": to_unit_chw(frame_rgb, self.size)})["depth"]
        return depth[:, None]


def no_depth() -> np.ndarray:
    """A map whose maximum is 0: the pose graph then keeps every pixel (the authors' t = 0, no masking)."""
    return np.zeros((1, 1, 8, 8), np.float32)


def camera_inputs(K: np.ndarray, frame_size: tuple[int, int]) -> dict[str, np.ndarray]:
    return {
        "K": np.asarray(K, np.float32).reshape(1, 3, 3),
        "image_size": np.array([[frame_size[0], frame_size[1]]], np.float32),
    }


class PoseModel:
    """EffHandEgoNet3D with SHARP masking: frame + raw depth + K of the frame -> both hands in 2D and 3D."""

    def __init__(self, stage: StageSession, threshold: float | None = None) -> None:
        self.stage = stage
        self.size = _size_fact(stage, stage.facts)
        self.threshold = float(_fact(stage, stage.facts, "default_threshold") if threshold is None else threshold)
        self.joints = int(_fact(stage, stage.facts, "num_joints"))

    def __call__(self, frame_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray) -> Hands:
        h, w = frame_rgb.shape[:2]
        feeds = {
            "image": to_unit_chw(frame_rgb, self.size),
            "depth": np.asarray(depth, np.float32),
            **camera_inputs(K, (w, h)),
            "threshold": np.array([self.threshold], np.float32),
        }
        return hands_from_outputs(self.stage.run(feeds))


class FusedFrameModel:
    """frame.onnx: depth + mask + pose in one graph (one call a frame, no depth map crossing the boundary)."""

    def __init__(self, stage: StageSession, threshold: float | None = None) -> None:
        self.stage = stage
        depth_facts = _fact(stage, stage.facts, "depth")
        pose_facts = _fact(stage, stage.facts, "pose")
        self.depth_size = _size_fact(stage, depth_facts)
        self.size = _size_fact(stage, pose_facts)
        self.threshold = float(pose_facts["default_threshold"] if threshold is None else threshold)

    def __call__(self, frame_rgb: np.ndarray, K: np.ndarray) -> Hands:
        h, w = frame_rgb.shape[:2]
        feeds = {
            "image_depth": to_unit_chw(frame_rgb, self.depth_size),
            "image": to_unit_chw(frame_rgb, self.size),
            **camera_inputs(K, (w, h)),
            "threshold": np.array([self.threshold], np.float32),
        }
        return hands_from_outputs(self.stage.run(feeds))


@dataclass
class DetectedObject:
    box_xyxy: np.ndarray  # (4,) original-frame pixels
    object_id: int  # H2O object id, 1..8 (0 is never reported: no object is None)
    name: str
    score: float


class DetectorModel:
    """YOLOv7: a frame -> the manipulated object (or None), with letterbox, NMS and the authors' choice rule.

    The geometry and selection helpers live in `runtime.detection`; this class only wires them to the session.
    """

    def __init__(self, stage: StageSession) -> None:
        from runtime import detection

        self.detection = detection
        self.stage = stage
        self.size = _size_fact(stage, stage.facts)
        self.pad_value = int(_fact(stage, stage.facts, "letterbox_pad_value"))
        self.conf = float(_fact(stage, stage.facts, "conf_threshold"))
        self.iou = float(_fact(stage, stage.facts, "iou_threshold"))
        self.object_names = list(_fact(stage, stage.facts, "object_names"))

    def __call__(self, frame_rgb: np.ndarray) -> DetectedObject | None:
        d = self.detection
        image, geometry = d.letterbox(frame_rgb, self.size, self.pad_value)
        predictions = self.stage.run({"images": image})["predictions"][0]
        detections = d.postprocess(predictions, geometry, self.conf, self.iou)
        chosen = d.choose_object(detections)
        if chosen is None:
            return None
        object_id = int(chosen.class_index) + 1
        name = self.object_names[object_id] if 0 <= object_id < len(self.object_names) else f"object {object_id}"
        return DetectedObject(np.asarray(chosen.box_xyxy, np.float32), object_id, name, float(chosen.score))


@dataclass
class ActionResult:
    label_id: int  # class index, = H2O action_label - 1
    name: str
    probability: float
    top5: list[tuple[int, str, float]]
    logits: np.ndarray


class ActionModel:
    """Hand3DActionTransformer: one clip of frame vectors -> the action, its probability and the top 5."""

    def __init__(self, stage: StageSession) -> None:
        self.stage = stage
        self.clip_length = int(_fact(stage, stage.facts, "clip_length"))
        self.vector_length = int(_fact(stage, stage.facts, "frame_vector_length"))
        self.action_names = list(_fact(stage, stage.facts, "action_names"))
        self.object_names = list(_fact(stage, stage.facts, "object_names"))
        self.layout = {k: tuple(v) for k, v in _fact(stage, stage.facts, "frame_vector_layout").items()}

    def __call__(self, clip: np.ndarray) -> ActionResult:
        clip = np.asarray(clip, np.float32)
        if clip.shape != (self.clip_length, self.vector_length):
            raise ValueError(f"a clip is ({self.clip_length}, {self.vector_length}), got {clip.shape}")
        logits = self.stage.run({"frames": clip[None]})["logits"][0]
        p = softmax(logits.astype(np.float64))
        order = np.argsort(-p, kind="stable")[:5]
        top5 = [(int(i), self.action_names[i], float(p[i])) for i in order]
        best = int(order[0])
        return ActionResult(best, self.action_names[best], float(p[best]), top5, logits)
