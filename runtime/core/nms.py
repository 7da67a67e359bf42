"""Greedy IoU suppression in compiled code: onnxruntime's CPU NonMaxSuppression kernel on one class.

Why this kernel, not OpenCV's `cv2.dnn.NMSBoxesBatched`: onnxruntime computes IoU in float32 with the
same operations as `torchvision.ops.nms` (the official YOLOv7 NMS) and the reference
(`sharp_ref.yolov7_nms`): intersection clamped at 0, areas without +1, inter / (a + b - inter), a box
suppressed when the IoU is strictly greater than the threshold, equal scores taken lower index first.
It also stops once `max_keep` boxes are kept. OpenCV computes the IoU of (x, y, w, h) rectangles in
double precision (so boxes near the threshold can be decided differently), offsets classes by its own
max coordinate + 1, and has no cap on kept boxes: 2.3 s and more for 25,000 YOLO-like candidates on the
project's 2-core Xeon, against about 0.4 ms for this kernel (BENCHMARKS.md, benchmarks/opencv_nms_check.py).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import onnxruntime as ort

from runtime.core.onnx_bytes import FLOAT, INT64, model, node, value_info
from runtime.core.ort_session import ort_session

_INPUTS = ("boxes", "scores", "max_keep", "iou_threshold")


def nms_model() -> bytes:
    """ModelProto bytes: selected = NonMaxSuppression(boxes (1,n,4), scores (1,1,n), max_keep, iou)."""
    inputs = [value_info("boxes", FLOAT, (1, "n", 4)), value_info("scores", FLOAT, (1, 1, "n")),
              value_info("max_keep", INT64, (1,)), value_info("iou_threshold", FLOAT, (1,))]
    return model([node("NonMaxSuppression", _INPUTS, ("selected",))], "sharp_nms", inputs,
                 [value_info("selected", INT64, ("k", 3))])


@lru_cache(maxsize=1)
def _session() -> ort.InferenceSession:
    return ort_session(nms_model(), threads=1)  # the kernel is sequential; a pool would only add wake-ups


def float32_threshold(iou_threshold: float) -> np.float32:
    """The largest float32 <= the threshold: `iou32 > it` then means exactly `iou32 > iou_threshold` in
    double, the comparison torchvision makes (float32(0.3) > 0.3 would otherwise keep an IoU of 0.3)."""
    t = np.float32(iou_threshold)
    return np.nextafter(t, np.float32(-np.inf)) if float(t) > iou_threshold else t


_LOW32 = np.uint64(0xFFFFFFFF)


def best_first(scores: np.ndarray) -> np.ndarray:
    """Indices ordering positive float32 scores best first, equal scores lower index first.

    One sort of 64-bit keys (the score's bits above, the inverted index below; positive floats order
    as their bit patterns do): about 10x faster than a stable argsort at 25,000 scores.
    """
    scores = np.ascontiguousarray(scores, np.float32)
    if not (scores > 0).all():
        raise ValueError("best_first needs positive scores")
    key = (scores.view(np.uint32).astype(np.uint64) << np.uint64(32)) | (_LOW32 - np.arange(len(scores), dtype=np.uint64))
    key.sort()
    return (_LOW32 - (key[::-1] & _LOW32)).astype(np.int64)


def greedy_nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float,
               max_keep: int | None = None) -> np.ndarray:
    """Indices kept by greedy NMS, best score first (ties: lower index first), at most `max_keep`.

    Boxes are (n, 4) float32 corners; for class-aware NMS offset each class's boxes first. Positive
    scores are put in order here: the kernel's heap then pops ~30% faster.
    """
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
    n = len(scores)
    limit = n if max_keep is None else min(int(max_keep), n)
    if n == 0 or limit <= 0:
        return np.zeros(0, np.int64)
    boxes = np.ascontiguousarray(boxes_xyxy, np.float32).reshape(n, 4)
    scores = np.ascontiguousarray(scores, np.float32).reshape(n)
    order = best_first(scores) if (scores > 0).all() else None
    if order is not None:  # positions in the sorted arrays keep the tie order: lower index first
        boxes, scores = boxes[order], scores[order]
    feeds = {"boxes": boxes.reshape(1, n, 4), "scores": scores.reshape(1, 1, n),
             "max_keep": np.array([limit], np.int64),
             "iou_threshold": np.array([float32_threshold(iou_threshold)], np.float32)}
    kept = _session().run(None, feeds)[0][:, 2]
    return kept if order is None else order[kept]
