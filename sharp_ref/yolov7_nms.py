"""The reference detector NMS: official YOLOv7 `non_max_suppression` semantics, written in torch.

torchvision is not a dependency, so `box_nms` stands in for `torchvision.ops.nms` with its CPU kernel's
arithmetic: float32 xyxy boxes, areas (x2 - x1) * (y2 - y1) without +1, intersection clamped at 0,
IoU = inter / (area_kept + area_other - inter), and a box is suppressed when that float32 IoU, compared
in double precision with the threshold, is strictly greater. The detector rule around it is YOLOv7's
(`utils/general.py`): objectness > conf, score = objectness x class score (objectness alone when
nc = 1), best class only, score > conf, at most `max_nms` highest-scoring candidates, class-aware by
adding class x `max_wh` to the coordinates, at most `max_det` kept, best first.

Where the official code leaves the order of equal scores to an unstable sort, this reference fixes it:
equal scores keep the lower candidate index first (stable sorts throughout). The runtime's compiled NMS
(`runtime.core.detection`) must reproduce this selection exactly; tests/test_nms.py checks it.
"""

from __future__ import annotations

import torch

from runtime.core.facts import (
    DETECTOR_CLASS_OFFSET,
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_IOU_THRESHOLD,
    DETECTOR_MAX_DETECTIONS,
    DETECTOR_MAX_NMS_CANDIDATES,
)


def box_iou_one(box: torch.Tensor, boxes: torch.Tensor, area: torch.Tensor, areas: torch.Tensor) -> torch.Tensor:
    """float32 IoU of one kept xyxy box with each of `boxes`, in torchvision's order of operations."""
    w = (torch.minimum(box[2], boxes[:, 2]) - torch.maximum(box[0], boxes[:, 0])).clamp(min=0)
    h = (torch.minimum(box[3], boxes[:, 3]) - torch.maximum(box[1], boxes[:, 1])).clamp(min=0)
    inter = w * h
    return inter / (area + areas - inter)


def box_nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
            max_keep: int | None = None) -> torch.Tensor:
    """Greedy NMS as `torchvision.ops.nms`: indices kept, best score first (ties: lower index first).

    `max_keep` stops after that many kept boxes; the first k picks of a greedy pass never depend on
    later ones, so this equals the full pass truncated to k (what YOLOv7 does with `i[:max_det]`).
    """
    boxes = boxes.to(torch.float32)
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    order = torch.argsort(scores, descending=True, stable=True)
    keep: list[int] = []
    while order.numel() and (max_keep is None or len(keep) < max_keep):
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        iou = box_iou_one(boxes[i], boxes[rest], areas[i], areas[rest])
        order = rest[~(iou.double() > iou_threshold)]  # NaN IoU never suppresses, as in torchvision
    return torch.tensor(keep, dtype=torch.int64)


def xywh_to_xyxy(xywh: torch.Tensor) -> torch.Tensor:
    """(cx, cy, w, h) -> (x1, y1, x2, y2), as YOLOv7's xywh2xyxy."""
    out = xywh.clone()
    out[:, 0] = xywh[:, 0] - xywh[:, 2] / 2
    out[:, 1] = xywh[:, 1] - xywh[:, 3] / 2
    out[:, 2] = xywh[:, 0] + xywh[:, 2] / 2
    out[:, 3] = xywh[:, 1] + xywh[:, 3] / 2
    return out


def candidates(x: torch.Tensor, conf_threshold: float, max_nms: int) -> torch.Tensor:
    """One image's decoded predictions (N, 5+nc) -> candidates (n, 6) [x1, y1, x2, y2, score, class]."""
    x = x[x[:, 4] > conf_threshold].to(torch.float32)
    nc = x.shape[1] - 5
    cls_scores = x[:, 4:5] if nc == 1 else x[:, 5:] * x[:, 4:5]
    conf, j = cls_scores.max(1, keepdim=True)
    det = torch.cat((xywh_to_xyxy(x[:, :4]), conf, j.to(torch.float32)), 1)[conf.view(-1) > conf_threshold]
    if det.shape[0] > max_nms:
        det = det[torch.argsort(det[:, 4], descending=True, stable=True)[:max_nms]]
    return det


def non_max_suppression(prediction: torch.Tensor, conf_threshold: float = DETECTOR_CONF_THRESHOLD,
                        iou_threshold: float = DETECTOR_IOU_THRESHOLD,
                        max_det: int | None = DETECTOR_MAX_DETECTIONS,
                        max_nms: int = DETECTOR_MAX_NMS_CANDIDATES,
                        max_wh: float = DETECTOR_CLASS_OFFSET) -> list[torch.Tensor]:
    """(B, N, 5+nc) decoded predictions -> per image (n, 6) [x1, y1, x2, y2, score, class], best first."""
    if prediction.ndim == 2:
        prediction = prediction[None]
    out = []
    for x in prediction:
        det = candidates(x, conf_threshold, max_nms)
        offset_boxes = det[:, :4] + det[:, 5:6] * max_wh
        keep = box_nms(offset_boxes, det[:, 4], iou_threshold, max_det)
        out.append(det[keep])
    return out
