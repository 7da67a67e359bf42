"""The torch reference of what `sharp-run` computes: the oracle its per-frame and per-window outputs are checked against.

frame -> DPT-Hybrid depth -> SHARP mask -> EffHandEgoNet3D -> 3D hands (torch), object from the torch
YOLOv7 and the reference NMS (`sharp_ref.yolov7_nms`; letterbox and box mapping by the shared torch-free
helpers), frame vectors and clip sampling from
`runtime.core.frame_vector` (the layout has one implementation), action from the Hand3DActionTransformer.
Presence, present flags and the action choice are computed here in torch, independently of the runtime.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from runtime.core import detection, stage_inputs
from runtime.core.contract import POSE
from runtime.core.facts import (
    CLIP_LENGTH,
    DEFAULT_THRESHOLD,
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_IOU_THRESHOLD,
    H2O_ACTIONS,
)
from runtime.core.frame_vector import frame_vector, sample_indices
from sharp_ref import yolov7_nms


@dataclass
class ReferenceFrame:
    presence: np.ndarray  # (2,)
    present: np.ndarray  # (2,) bool
    uv: np.ndarray  # (42,2) px
    z_mm: np.ndarray  # (42,)
    xyz_mm: np.ndarray  # (42,3)
    depth: np.ndarray | None  # (h,w) raw depth, None without a depth stage
    box_xyxy: np.ndarray | None = None
    object_id: int = 0
    object_score: float | None = None


@dataclass
class ReferenceAction:
    frames: np.ndarray  # absolute frame indices of the clip
    logits: np.ndarray  # (36,)
    label_id: int
    name: str
    probability: float


class TorchDetector:
    """The torch YOLOv7 (decoded pre-NMS output) between the shared letterbox, the reference NMS
    (`sharp_ref.yolov7_nms`) and the shared box-mapping and choice helpers:
    frame -> (box_xyxy in frame px, H2O object id, score), or None when nothing is detected."""

    def __init__(self, model: nn.Module, rule: str = "best", conf: float = DETECTOR_CONF_THRESHOLD,
                 iou: float = DETECTOR_IOU_THRESHOLD) -> None:
        self.model = model.eval()
        self.choose = detection.choose_manipulated_object if rule == "best" else detection.authors_choice
        self.conf, self.iou = conf, iou

    @torch.no_grad()
    def __call__(self, frame_rgb: np.ndarray) -> tuple[np.ndarray, int, float] | None:
        feeds, box = stage_inputs.detector_inputs(frame_rgb)
        predictions = self.model(torch.from_numpy(feeds["images"]))
        (found,) = yolov7_nms.non_max_suppression(predictions, self.conf, self.iou)
        found = detection.to_frame(found.numpy(), box)
        obj = self.choose(found)
        return None if obj.object_id == 0 else (np.asarray(obj.box, np.float32), obj.object_id, obj.score)


class ReferencePipeline:
    """`pose`: sharp_ref.stages.PoseStage; `depth`: sharp_ref.dpt_hybrid.DepthStage (None: no masking) or
    another backend's stage with `depth_facts` saying its input size and resize rule (a depth file's facts);
    `action`: sharp_ref.stages.ActionStage; `detector`: frame -> (box_xyxy, object_id, score) or None,
    e.g. a `TorchDetector`."""

    def __init__(self, pose: nn.Module, action: nn.Module, depth: nn.Module | None = None,
                 detector: Callable[[np.ndarray], tuple[np.ndarray, int, float] | None] | None = None,
                 threshold: float = DEFAULT_THRESHOLD, depth_facts: dict | None = None) -> None:
        self.pose = pose.eval()
        self.depth_facts = depth_facts
        self.action_stage = action.eval()
        self.depth = depth.eval() if depth is not None else None
        self.detector = detector
        self.threshold = threshold

    @torch.no_grad()
    def frame(self, frame_rgb: np.ndarray, K: np.ndarray) -> ReferenceFrame:
        if self.depth is not None:
            image = stage_inputs.depth_inputs(frame_rgb, self.depth_facts)["image"]
            depth = self.depth(torch.from_numpy(image))[:, None]
        else:
            depth = torch.zeros(1, 1, 8, 8)  # max 0: the mask keeps everything
        feeds = stage_inputs.pose_inputs(frame_rgb, depth.numpy(), K, self.threshold)
        _, handedness, z, uv, xyz = self.pose(*(torch.from_numpy(feeds[k]) for k in POSE.input_names))
        prob = torch.softmax(handedness[0].double(), dim=-1)
        out = ReferenceFrame(
            presence=prob[:, 1].float().numpy(), present=(prob.argmax(dim=-1) == 1).numpy(),
            uv=uv[0].numpy(), z_mm=z[0].numpy(), xyz_mm=xyz[0].numpy(),
            depth=depth[0, 0].numpy() if self.depth is not None else None,
        )
        if self.detector is not None:
            found = self.detector(frame_rgb)
            if found is not None:
                out.box_xyxy, out.object_id, out.object_score = np.asarray(found[0], np.float32), int(found[1]), float(found[2])
        return out

    @staticmethod
    def vector(frame: ReferenceFrame, frame_size: tuple[int, int]) -> np.ndarray:
        return frame_vector(frame.uv, frame.z_mm, frame_size, frame.box_xyxy, frame.object_id)

    @torch.no_grad()
    def action(self, vectors: Sequence[np.ndarray] | np.ndarray, start: int, end: int) -> ReferenceAction:
        """The action over frames start..end (inclusive) of `vectors` (indexed by frame), sampled for eval."""
        frames = start + sample_indices(end - start + 1, CLIP_LENGTH, "uniform")
        clip = torch.from_numpy(np.stack([np.asarray(vectors[int(i)], np.float32) for i in frames]))[None]
        (logits,) = self.action_stage(clip)
        prob = torch.softmax(logits[0].double(), dim=-1)
        best = int(prob.argmax())
        return ReferenceAction(frames=frames, logits=logits[0].numpy(), label_id=best, name=H2O_ACTIONS[best],
                               probability=float(prob[best]))
