"""Detector pre/post-processing shared by the reference and the runtime (numpy + OpenCV only).

Letterbox a frame into the detector input, run class-aware NMS on the decoded predictions, map boxes
back to the frame, and choose SHARP's manipulated object for the frame vector. The arithmetic follows
the official YOLOv7 `detect.py` path (letterbox, `non_max_suppression`, `scale_coords`) so boxes match
what the SHARP authors fed their action model. NMS runs in compiled code (`runtime.core.nms`) and is bounded
as YOLOv7's: at most 30,000 candidates in, 300 detections out (`runtime.core.facts`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from runtime.core.facts import (
    DETECTOR_CLASS_OFFSET,
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_INPUT_SIZE,
    DETECTOR_IOU_THRESHOLD,
    DETECTOR_MAX_DETECTIONS,
    DETECTOR_MAX_NMS_CANDIDATES,
    DETECTOR_RESAMPLE,
    H2O_OBJECTS,
    LETTERBOX_PAD_VALUE,
)
from runtime.core.nms import best_first, greedy_nms
from runtime.core.resize import Resample, resize_rgb

MAX_DETECTIONS = DETECTOR_MAX_DETECTIONS  # names the exporter uses
MAX_NMS_CANDIDATES = DETECTOR_MAX_NMS_CANDIDATES


@dataclass(frozen=True)
class Letterbox:
    """How a frame was fitted into the detector input: scale, then (left, top) padding."""

    gain: float
    pad: tuple[int, int]  # (left, top) pixels actually added
    frame_size: tuple[int, int]  # (W, H) of the original frame
    input_size: tuple[int, int]  # (W, H) of the letterboxed image


def letterbox(frame: np.ndarray, size: int = DETECTOR_INPUT_SIZE, pad_value: int = LETTERBOX_PAD_VALUE,
              auto: bool = False, stride: int = 32, scaleup: bool = True,
              resample: Resample = DETECTOR_RESAMPLE) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio (bilinear), pad to `size` x `size` with `pad_value`.

    As the official letterbox: r = min(size/h, size/w); the resized frame is round(w r) x round(h r);
    the padding d is split round(d/2 - 0.1) before and round(d/2 + 0.1) after. `auto` pads only to a
    multiple of `stride` (detect.py's rectangular input); the exported graph needs the square default.
    `resample` is the file's resize rule (its facts' "resample"; YOLOv7's own is cv2.INTER_LINEAR).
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
        frame = resize_rgb(frame, (new_w, new_h), resample)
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


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one xyxy box with each of `boxes` (areas without +1, as torchvision); the exporter uses it
    to pick test thresholds far from every IoU of a sample."""
    iw = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    ih = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = iw * ih
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def _best_class(class_scores: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(nc, n) class scores -> (objectness x best class score, best class as float32), the first best
    on ties as torch's max; a NaN product gives a NaN score, as torch's max, so the filter drops it."""
    prod = class_scores * obj
    score = prod.max(0)
    is_best = (prod == score).astype(np.float32)
    nc = len(prod)
    weights = np.stack([np.arange(nc, dtype=np.float32), np.ones(nc, np.float32)])
    # einsum, not @: a BLAS call would leave OpenBLAS threads spinning beside onnxruntime's
    cls, count = np.einsum("kc,cn->kn", weights, is_best)
    tied = np.flatnonzero(count > 1)
    if len(tied):  # exact ties are rare: resolve only those rows
        cls[tied] = np.argmax(prod[:, tied] == score[tied], axis=0)
    return score, cls


def candidate_columns(predictions: np.ndarray, conf_threshold: float = DETECTOR_CONF_THRESHOLD,
                      max_candidates: int = DETECTOR_MAX_NMS_CANDIDATES) -> np.ndarray:
    """One image's decoded predictions (N, 5+nc) -> NMS candidates as rows x1, y1, x2, y2, score, class
    (shape (6, n)), in prediction order unless more than `max_candidates` passed.

    YOLOv7's rule: objectness > conf; score = objectness x best class score (objectness alone when
    nc = 1; the first best class on ties); score > conf; at most `max_candidates`, highest scores first
    (stable). Worked on contiguous columns: numpy reductions over a short last axis are slow.
    """
    p = np.asarray(predictions, np.float32)
    passed = p[:, 4] > conf_threshold
    rows = p if passed.all() else p.take(np.flatnonzero(passed), 0)
    cols = np.ascontiguousarray(rows.T)  # (5+nc, n)
    obj = cols[4]
    if len(cols) == 6:
        score, cls = obj.copy(), np.zeros(len(obj), np.float32)
    else:
        score, cls = _best_class(cols[5:], obj)
    out = np.empty((6, len(score)), np.float32)
    half = cols[2:4] / 2
    np.subtract(cols[0:2], half, out=out[0:2])
    np.add(cols[0:2], half, out=out[2:4])
    out[4], out[5] = score, cls
    keep = score > conf_threshold
    if not keep.all():
        out = out[:, keep]
    if out.shape[1] > max_candidates:
        out = out[:, best_first(out[4])[:max_candidates]]
    return out


def candidates(predictions: np.ndarray, conf_threshold: float = DETECTOR_CONF_THRESHOLD,
               max_candidates: int = DETECTOR_MAX_NMS_CANDIDATES) -> np.ndarray:
    """`candidate_columns` as rows: (n, 6) [x1, y1, x2, y2, score, class]."""
    return candidate_columns(predictions, conf_threshold, max_candidates).T.copy()


def nms_boxes(columns: np.ndarray) -> np.ndarray:
    """(n, 4) boxes for one class-agnostic NMS: class c shifted by c x DETECTOR_CLASS_OFFSET (YOLOv7's
    class-aware trick). A box with a NaN or a negative size never overlaps anything in the reference's
    arithmetic; it goes in as an empty box so the compiled kernel agrees."""
    boxes = columns[:4] + columns[5] * np.float32(DETECTOR_CLASS_OFFSET)
    sane = (boxes[2] >= boxes[0]) & (boxes[3] >= boxes[1])  # False for NaN too
    if not sane.all():
        boxes[:, ~sane] = 0.0
    return np.ascontiguousarray(boxes.T)


def non_max_suppression(predictions: np.ndarray, conf_threshold: float = DETECTOR_CONF_THRESHOLD,
                        iou_threshold: float = DETECTOR_IOU_THRESHOLD,
                        max_det: int | None = DETECTOR_MAX_DETECTIONS,
                        max_candidates: int = DETECTOR_MAX_NMS_CANDIDATES) -> list[np.ndarray]:
    """Decoded predictions (B, N, 5+nc) -> per image (n, 6) [x1, y1, x2, y2, score, class], best first.

    The official YOLOv7 selection (`sharp_ref.yolov7_nms`, equal on the same predictions): candidates
    as `candidate_columns`, then one greedy NMS over class-shifted boxes in onnxruntime's compiled kernel,
    which stops at `max_det` kept (None: no cap).
    """
    if not 0.0 <= conf_threshold <= 1.0:  # as YOLOv7 asserts; scores above it are then positive
        raise ValueError(f"conf_threshold must be in [0, 1], got {conf_threshold}")
    predictions = np.asarray(predictions, dtype=np.float32)
    if predictions.ndim == 2:
        predictions = predictions[None]
    results = []
    for p in predictions:
        cols = candidate_columns(p, conf_threshold, max_candidates)
        keep = greedy_nms(nms_boxes(cols), cols[4], iou_threshold, max_det)
        results.append(np.ascontiguousarray(cols[:, keep].T))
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


def to_frame(detections: np.ndarray, box: Letterbox) -> np.ndarray:
    """(n, 6) detections in letterboxed-input pixels -> the same in the frame's pixels (a copy)."""
    out = np.array(detections, dtype=np.float32, copy=True)
    out[:, :4] = scale_boxes(out[:, :4], box.input_size, box.frame_size)
    return out


def graph_detections(rows: np.ndarray, boxes: Sequence[Letterbox]) -> list[np.ndarray]:
    """`detector_nms.onnx`'s `detections` (K, 7) [batch, x1, y1, x2, y2, score, class] -> per image
    (n, 6) in its frame's pixels, as the graph ordered them (its NMS is final; nothing is redone)."""
    rows = np.asarray(rows, np.float32).reshape(-1, 7)
    return [to_frame(rows[rows[:, 0] == b, 1:], lb) for b, lb in enumerate(boxes)]


def detect_postprocess(predictions: np.ndarray, boxes: Sequence[Letterbox],
                       conf_threshold: float = DETECTOR_CONF_THRESHOLD,
                       iou_threshold: float = DETECTOR_IOU_THRESHOLD) -> list[np.ndarray]:
    """NMS, then each image's boxes in its own frame's pixels: per image (n, 6) as `non_max_suppression`."""
    return [to_frame(det, lb) for det, lb in
            zip(non_max_suppression(predictions, conf_threshold, iou_threshold), boxes)]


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
