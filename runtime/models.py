"""One small class per stage: a checked session plus the pre- and post-processing around it.

Every constant (input sizes, threshold, class names, clip length) is read from the file's `sharp.facts`
metadata, so a model exported with other values runs correctly without a runtime change. Normalisation,
masking and lifting live inside the graphs; the runtime only resizes frames and reads outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.core import stage_inputs as inputs
from runtime.core.facts import DPT_HYBRID
from runtime.core.stage_inputs import resample_rule
from runtime.session import RuntimeModelError, StageSession


def depth_backend(facts: dict) -> str:
    """The depth network a depth file holds (1.1 "backend" fact); every 1.0 depth file is DPT-Hybrid."""
    return str(facts.get("backend", DPT_HYBRID))


def _size_fact(stage: StageSession, facts: dict, input_name: str, key: str = "input_size") -> tuple[int, int]:
    """(w, h) from facts [h, w], checked against the graph's fixed input shape when it has one."""
    try:
        h, w = (int(v) for v in facts[key])
    except (KeyError, TypeError, ValueError):
        raise RuntimeModelError(f"{stage.path.name}: metadata facts lack a valid {key!r}") from None
    shape = next((i.shape for i in stage.session.get_inputs() if i.name == input_name), None)
    if shape is not None and all(isinstance(d, int) for d in shape[-2:]) and tuple(shape[-2:]) != (h, w):
        raise RuntimeModelError(
            f"{stage.path.name}: metadata says {key} {h}x{w} but input {input_name!r} is {shape[-2]}x{shape[-1]}"
        )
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


def hands_from_outputs(out: dict[str, np.ndarray]) -> Hands:
    logits = out["handedness"][0].astype(np.float64)  # (2 hands, 2: absent, present)
    return Hands(
        presence=softmax(logits)[:, 1].astype(np.float32),
        present=np.argmax(logits, axis=-1) == 1,
        uv=out["uv"][0],
        z_mm=out["z"][0],
        xyz_mm=out["xyz"][0],
    )


class DepthModel:
    """Any depth backend (DPT-Hybrid, Depth Anything V2): a frame -> (1,1,h,w) relative inverse depth, as the
    pose graph takes it; size, resize rule and backend come from the file's facts."""

    def __init__(self, stage: StageSession) -> None:
        self.stage = stage
        self.size = _size_fact(stage, stage.facts, "image")
        self.resample = resample_rule(stage.facts, stage.path.name)
        self.backend = depth_backend(stage.facts)

    def __call__(self, frame_rgb: np.ndarray) -> np.ndarray:
        depth = self.stage.run(inputs.depth_inputs(frame_rgb, self.stage.facts))["depth"]
        return depth[:, None]


def no_depth() -> np.ndarray:
    """A map whose maximum is 0: the pose graph then keeps every pixel (the authors' t = 0, no masking)."""
    return np.zeros((1, 1, 8, 8), np.float32)


class PoseModel:
    """EffHandEgoNet3D with SHARP masking: frame + raw depth + K of the frame -> both hands in 2D and 3D."""

    def __init__(self, stage: StageSession, threshold: float | None = None) -> None:
        self.stage = stage
        self.size = _size_fact(stage, stage.facts, "image")
        self.threshold = float(_fact(stage, stage.facts, "default_threshold") if threshold is None else threshold)
        self.joints = int(_fact(stage, stage.facts, "num_joints"))
        self.resample = resample_rule(stage.facts, stage.path.name)

    def __call__(self, frame_rgb: np.ndarray, depth: np.ndarray, K: np.ndarray) -> Hands:
        feeds = inputs.pose_inputs(frame_rgb, depth, K, self.threshold, self.stage.facts)
        return hands_from_outputs(self.stage.run(feeds))


class FusedFrameModel:
    """frame.onnx: depth + mask + pose in one graph (one call a frame, no depth map crossing the boundary)."""

    def __init__(self, stage: StageSession, threshold: float | None = None) -> None:
        self.stage = stage
        depth_facts = _fact(stage, stage.facts, "depth")
        pose_facts = _fact(stage, stage.facts, "pose")
        self.depth_size = _size_fact(stage, depth_facts, "image_depth")
        self.size = _size_fact(stage, pose_facts, "image")
        self.threshold = float(pose_facts["default_threshold"] if threshold is None else threshold)
        self.depth_resample = resample_rule(depth_facts, stage.path.name)
        self.resample = resample_rule(pose_facts, stage.path.name)
        self.depth_backend = depth_backend(depth_facts)

    def __call__(self, frame_rgb: np.ndarray, K: np.ndarray) -> Hands:
        feeds = inputs.frame_inputs(frame_rgb, K, self.threshold, self.stage.facts)
        return hands_from_outputs(self.stage.run(feeds))


@dataclass
class DetectedObject:
    box_xyxy: np.ndarray  # (4,) original-frame pixels
    object_id: int  # H2O object id = detector class + 1 (never 0: no object is None)
    name: str
    score: float


OBJECT_RULES = ("best", "authors")  # highest score after NMS / the SHARP authors' file-reading rule


class DetectorModel:
    """YOLOv7: a frame -> the manipulated object (or None): letterbox, NMS, box back to the frame, choice.

    The geometry and selection live in `runtime.core.detection` (shared with the reference); thresholds, input
    size, pad value and class names come from the file's metadata.
    """

    def __init__(self, stage: StageSession, rule: str = "best") -> None:
        from runtime.core import detection

        if rule not in OBJECT_RULES:
            raise RuntimeModelError(f"unknown object rule {rule!r}; choose from {', '.join(OBJECT_RULES)}")
        self.detection = detection
        self.stage = stage
        # checked here, once; the input builder (runtime.core.stage_inputs.detector_inputs) reads the same facts
        w, h = _size_fact(stage, stage.facts, "images")
        if w != h:
            raise RuntimeModelError(f"{stage.path.name}: the detector input must be square, metadata says {w}x{h}")
        int(_fact(stage, stage.facts, "letterbox_pad_value"))
        resample_rule(stage.facts, stage.path.name)  # 1.2 key; older files: cv2_linear
        self.conf = float(_fact(stage, stage.facts, "conf_threshold"))
        self.iou = float(_fact(stage, stage.facts, "iou_threshold"))
        if not (0.0 <= self.conf <= 1.0 and 0.0 <= self.iou <= 1.0):
            raise RuntimeModelError(f"{stage.path.name}: metadata thresholds must lie in [0, 1] "
                                    f"(conf_threshold {self.conf}, iou_threshold {self.iou})")
        object_names = list(_fact(stage, stage.facts, "object_names"))
        class_names = list(stage.facts.get("class_names", object_names[1:]))
        # object id = class + 1; named as the detector's classes (H2O's names for an H2O detector)
        self.names = ["background", *class_names]
        self.choose = detection.choose_manipulated_object if rule == "best" else detection.authors_choice
        # detector_nms.onnx takes the thresholds as inputs and does NMS itself: its `detections` are final
        self.input_names = tuple(i.name for i in stage.session.get_inputs())
        self.graph_nms = "detections" in {o.name for o in stage.session.get_outputs()}

    def __call__(self, frame_rgb: np.ndarray) -> DetectedObject | None:
        d = self.detection
        feeds, box = inputs.detector_inputs(frame_rgb, self.stage.facts, self.input_names)
        if self.graph_nms:
            (detections,) = d.graph_detections(self.stage.run(feeds, ["detections"])["detections"], [box])
        else:
            predictions = self.stage.run(feeds, ["predictions"])["predictions"]
            (detections,) = d.detect_postprocess(predictions, [box], self.conf, self.iou)
        chosen = self.choose(detections)
        if chosen.object_id == 0:
            return None
        i = chosen.object_id
        name = self.names[i] if i < len(self.names) else f"object{i}"
        return DetectedObject(np.asarray(chosen.box, np.float32), i, name, float(chosen.score))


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
        logits = self.stage.run(inputs.action_inputs(clip))["logits"][0]
        p = softmax(logits.astype(np.float64))
        order = np.argsort(-p, kind="stable")[:5]
        top5 = [(int(i), self.action_names[i], float(p[i])) for i in order]
        best = int(order[0])
        return ActionResult(best, self.action_names[best], float(p[best]), top5, logits)
