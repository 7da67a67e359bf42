"""Detector pre/post-processing shared by the reference and the runtime (numpy + OpenCV only).

Letterbox a frame into the detector input, run class-aware NMS on the decoded predictions, map boxes
back to the frame, and choose SHARP's manipulated object for the frame vector. The arithmetic follows
the official YOLOv7 `detect.py` path (letterbox, `non_max_suppression`, `scale_coords`) so boxes match
what the SHARP authors fed their action model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from runtime.facts import (
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_INPUT_SIZE,
    DETECTOR_IOU_THRESHOLD,
    FRAME_VECTOR_LAYOUT,
    H2O_OBJECTS,
    LETTERBOX_PAD_VALUE,
)

MAX_DETECTIONS = 300  # per image after NMS, as detect.py
MAX_NMS_CANDIDATES = 30000  # highest-scoring boxes entering NMS, as detect.py


@dataclass(frozen=True)
class Letterbox:
    """How a frame was fitted into the detector input: scale, then (left, top) padding."""

    gain: float
    pad: tuple[int, int]  # (left, top) pixels actually added
    frame_size: tuple[int, int]  # (W, H) of the original frame
    input_size: tuple[int, int]  # (W, H) of the letterboxed image


def letterbox(frame: np.ndarray, size: int = DETECTOR_INPUT_SIZE, pad_value: int = LETTERBOX_PAD_VALUE,
              auto: bool = False, stride: int = 32, scaleup: bool = True) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio (bilinear), pad to `size` x `size` with `pad_value`.

    As the official letterbox: r = min(size/h, size/w); the resized frame is round(w r) x round(h r);
    the padding d is split round(d/2 - 0.1) before and round(d/2 + 0.1) after. `auto` pads only to a
    multiple of `stride` (detect.py's rectangular input); the exported graph needs the square default.
    """
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 frame, got shape {frame.shape}")
    h, w = frame.shape[:2]
    r = min(size / h, size / w)
    if not scaleup:
        r = min(r, 1.0)
    new_w, new_h = int(round(w * r)), int(round(h * r))
    dw, dh = size - new_w, size - new_h
    if auto:
        dw, dh = dw % stride, dh % stride
    if (new_w, new_h) != (w, h):
        frame = cv2.resize(frame, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    left, right = int(round(dw / 2 - 0.1)), int(round(dw / 2 + 0.1))
    top, bottom = int(round(dh / 2 - 0.1)), int(round(dh / 2 + 0.1))
    image = cv2.copyMakeBorder(frame, top, bottom, left, right, cv2.BORDER_CONSTANT,
                               value=(pad_value, pad_value, pad_value))
    return image, Letterbox(gain=r, pad=(left, top), frame_size=(w, h), input_size=(image.shape[1], image.shape[0]))


def to_input(images: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    """Letterboxed uint8 HxWx3 RGB image(s) -> float32 (B, 3, H, W) in [0, 1], the graph's `images`."""
    batch = images if isinstance(images, np.ndarray) else np.stack(images)
    if batch.ndim == 3:
        batch = batch[None]
    return np.ascontiguousarray(batch.transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)


def preprocess(frames_rgb: Sequence[np.ndarray]) -> tuple[np.ndarray, list[Letterbox]]:
    """RGB uint8 frames -> the detector input batch and each frame's letterbox."""
    boxed = [letterbox(f) for f in frames_rgb]
    return to_input([b[0] for b in boxed]), [b[1] for b in boxed]


def xywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    """(cx, cy, w, h) -> (x1, y1, x2, y2)."""
    out = np.empty_like(boxes)
    out[..., 0] = boxes[..., 0] - boxes[..., 2] / 2
    out[..., 1] = boxes[..., 1] - boxes[..., 3] / 2
    out[..., 2] = boxes[..., 0] + boxes[..., 2] / 2
    out[..., 3] = boxes[..., 1] + boxes[..., 3] / 2
    return out


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one xyxy box with each of `boxes` (areas without +1, as torchvision)."""
    iw = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    ih = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = iw * ih
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS: indices kept, best score first; a box goes when its IoU with a kept one > threshold.

    Equal scores keep the lower index first (a stable sort), as onnxruntime's NonMaxSuppression does.
    """
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size:
        i = order[0]
        keep.append(int(i))
        if order.size == 1:
            break
        rest = order[1:]
        order = rest[box_iou(boxes[i], boxes[rest]) <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def non_max_suppression(predictions: np.ndarray, conf_threshold: float = DETECTOR_CONF_THRESHOLD,
                        iou_threshold: float = DETECTOR_IOU_THRESHOLD, max_det: int | None = MAX_DETECTIONS,
                        max_candidates: int = MAX_NMS_CANDIDATES) -> list[np.ndarray]:
    """Decoded predictions (B, N, 5+nc) -> per image (n, 6) [x1, y1, x2, y2, score, class], best first.

    detect.py's rule: score = objectness x best class score (objectness alone when nc = 1); keep
    score > conf; class-aware NMS (boxes of different classes never suppress each other); at most
    `max_det` per image (None: no cap).
    """
    predictions = np.asarray(predictions, dtype=np.float32)
    if predictions.ndim == 2:
        predictions = predictions[None]
    nc = predictions.shape[-1] - 5
    results = []
    for p in predictions:
        p = p[p[:, 4] > conf_threshold]
        cls_scores = p[:, 4:5] if nc == 1 else p[:, 5:] * p[:, 4:5]
        cls = cls_scores.argmax(1)
        score = cls_scores[np.arange(len(p)), cls]
        det = np.concatenate([xywh_to_xyxy(p[:, :4]), score[:, None], cls[:, None].astype(np.float32)], 1)
        det = det[score > conf_threshold]
        if len(det) > max_candidates:
            det = det[np.argsort(-det[:, 4], kind="stable")[:max_candidates]]
        keep = [idx[nms(det[idx, :4], det[idx, 4], iou_threshold)] for c in np.unique(det[:, 5])
                for idx in [np.flatnonzero(det[:, 5] == c)]]
        kept = det[np.concatenate(keep)] if keep else det[:0]
        kept = kept[np.argsort(-kept[:, 4], kind="stable")]
        results.append(kept[:max_det] if max_det is not None else kept)
    return results


def scale_boxes(boxes: np.ndarray, input_size: tuple[int, int], frame_size: tuple[int, int]) -> np.ndarray:
    """xyxy boxes in letterboxed-input pixels -> frame pixels, clipped to the frame.

    As official `scale_coords`: gain and padding are recomputed from the sizes, pad = (W - w0 g) / 2,
    which can sit half a pixel off the integer pad letterbox applied; this keeps boxes identical to
    the ones the SHARP authors used. Sizes are (W, H).
    """
    (in_w, in_h), (w0, h0) = input_size, frame_size
    g = min(in_h / h0, in_w / w0)
    pad_x, pad_y = (in_w - w0 * g) / 2, (in_h - h0 * g) / 2
    out = np.array(boxes, dtype=np.float32, copy=True)
    out[..., [0, 2]] = np.clip((out[..., [0, 2]] - pad_x) / g, 0, w0)
    out[..., [1, 3]] = np.clip((out[..., [1, 3]] - pad_y) / g, 0, h0)
    return out


def detect_postprocess(predictions: np.ndarray, boxes: Sequence[Letterbox],
                       conf_threshold: float = DETECTOR_CONF_THRESHOLD,
                       iou_threshold: float = DETECTOR_IOU_THRESHOLD) -> list[np.ndarray]:
    """NMS, then each image's boxes in its own frame's pixels: per image (n, 6) as `non_max_suppression`."""
    out = []
    for det, lb in zip(non_max_suppression(predictions, conf_threshold, iou_threshold), boxes):
        det = det.copy()
        det[:, :4] = scale_boxes(det[:, :4], lb.input_size, lb.frame_size)
        out.append(det)
    return out


# --- SHARP's manipulated object ----------------------------------------------------------------------
@dataclass(frozen=True)
class ManipulatedObject:
    """The one object a frame vector carries: xyxy box in frame pixels, H2O object id, score."""

    box: tuple[float, float, float, float]
    object_id: int  # 1..8 (detector class + 1); 0 = no object
    score: float

    @property
    def name(self) -> str:
        return H2O_OBJECTS[self.object_id] if 0 <= self.object_id < len(H2O_OBJECTS) else f"object{self.object_id}"


NO_OBJECT = ManipulatedObject(box=(0.0, 0.0, 0.0, 0.0), object_id=0, score=0.0)


def choose_manipulated_object(detections: np.ndarray) -> ManipulatedObject:
    """Live rule: the highest-scoring detection after NMS; id = class + 1; none -> zeros and id 0.

    H2O frames show one manipulated object, and the detector was fine-tuned on exactly those objects,
    so the most confident box is the natural single choice (ties: the first, as NMS ordered them).
    """
    if len(detections) == 0:
        return NO_OBJECT
    best = detections[int(np.argmax(detections[:, 4]))]
    return ManipulatedObject(box=tuple(float(v) for v in best[:4]), object_id=int(best[5]) + 1, score=float(best[4]))


def authors_choice(detections: np.ndarray) -> ManipulatedObject:
    """The SHARP authors' file-based rule, reproduced for comparisons.

    detect.py writes one line per detection in ascending confidence order; their reader keeps each
    class's first line (its lowest-confidence box) and, going through classes in order of first
    appearance, lets the last one win. So: the class whose weakest box is strongest, with that box.
    With no detection they left the label at the ground truth id; here it is 0 (no object).
    """
    if len(detections) == 0:
        return NO_OBJECT
    descending = np.argsort(-detections[:, 4], kind="stable")
    lines = detections[descending[::-1]]  # detect.py writes reversed(det)
    first: dict[int, np.ndarray] = {}
    for line in lines:
        first.setdefault(int(line[5]), line)
    chosen = list(first.values())[-1]
    return ManipulatedObject(box=tuple(float(v) for v in chosen[:4]), object_id=int(chosen[5]) + 1,
                             score=float(chosen[4]))


def object_features(obj: ManipulatedObject, frame_size: tuple[int, int]) -> np.ndarray:
    """The frame vector's object slots (9 values): the box corners (xmin,ymin) (xmax,ymin) (xmin,ymax)
    (xmax,ymax) each as (x/W, y/H), then the object id as a raw number. No object: all zeros."""
    start, stop = FRAME_VECTOR_LAYOUT["object_box"]
    assert stop - start == 8 and FRAME_VECTOR_LAYOUT["object_label"] == (stop, stop + 1)
    w, h = frame_size
    x1, y1, x2, y2 = obj.box
    corners = [(x1, y1), (x2, y1), (x1, y2), (x2, y2)]
    values = [v for x, y in corners for v in (x / w, y / h)] + [float(obj.object_id)]
    return np.asarray(values, dtype=np.float32)
