"""Detector stage: YOLOv7 / YOLOv7-tiny -> `detector.onnx` (and, with --detector-nms, `detector_nms.onnx`).

The graph is the fused fp32 model (conv+BN, RepConv and implicit layers folded) emitting the official
decoded pre-NMS output; it is checked against the unfused reference with the checkpoint's weights as
stored (fp16 files cast exactly to fp32, `ema` when the file has one). The NMS variant appends
onnxruntime's NonMaxSuppression with the thresholds as graph inputs.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
from torch import nn

from export.stage import ExportStage, float64_twin
from runtime.core import detection
from runtime.core.contract import DETECTOR, DETECTOR_NMS
from runtime.core.facts import (
    DETECTOR_CLASS_OFFSET,
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_INPUT_SIZE,
    DETECTOR_IOU_THRESHOLD,
    DETECTOR_MAX_DETECTIONS,
    H2O_OBJECTS,
)
from sharp_ref import yolov7_nms
from sharp_ref.yolov7 import YOLOv7, build_yolov7, default_names
from sharp_ref.yolov7_head import STRIDES
from sharp_ref.yolov7_init import calibration_images
from sharp_ref.yolov7_loading import model_from_checkpoint, read_detector_checkpoint


# The NMS graph; a separate contract so `detector.onnx` keeps the public one exactly.
class DetectorGraph(nn.Module):
    """images (B,3,640,640) RGB [0,1] -> predictions (B,N,5+nc)."""

    def __init__(self, model: YOLOv7):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model(images)


def _eager_nms(boxes: torch.Tensor, scores: torch.Tensor, max_per_class: torch.Tensor,
               iou_threshold: torch.Tensor, conf_threshold: torch.Tensor) -> torch.Tensor:
    """NonMaxSuppression's semantics in torch (only run while tracing): (K, 3) [batch, class, box]."""
    rows = []
    for b in range(boxes.shape[0]):
        for c in range(scores.shape[1]):
            s = scores[b, c]
            idx = torch.nonzero(s > conf_threshold, as_tuple=False).flatten()
            keep = yolov7_nms.box_nms(boxes[b, idx], s[idx], float(iou_threshold), int(max_per_class))
            rows += [[b, c, int(i)] for i in idx[keep]]
    return torch.tensor(rows, dtype=torch.int64).reshape(-1, 3)


class OrtNonMaxSuppression(torch.autograd.Function):
    """Traces to ONNX NonMaxSuppression (corner boxes); thresholds stay graph inputs."""

    @staticmethod
    def forward(ctx, boxes, scores, max_per_class, iou_threshold, conf_threshold):  # noqa: D102
        return _eager_nms(boxes, scores, max_per_class, iou_threshold, conf_threshold)

    @staticmethod
    def symbolic(g, boxes, scores, max_per_class, iou_threshold, conf_threshold):  # noqa: D102
        return g.op("NonMaxSuppression", boxes, scores, max_per_class, iou_threshold, conf_threshold,
                    center_point_box_i=0)


def class_scores(predictions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """detect.py's single-label scoring: (xyxy boxes, best score, per-class scores with only the best
    class of each box non-zero, shaped (B, nc, N) for NonMaxSuppression)."""
    xy, wh = predictions[..., 0:2], predictions[..., 2:4]
    boxes = torch.cat((xy - wh / 2, xy + wh / 2), -1)
    nc = predictions.shape[-1] - 5
    scores = predictions[..., 4:5] if nc == 1 else predictions[..., 5:] * predictions[..., 4:5]
    best, best_cls = scores.max(-1)
    is_best = torch.arange(nc, device=predictions.device) == best_cls.unsqueeze(-1)
    per_class = torch.where(is_best, best.unsqueeze(-1), torch.zeros_like(best).unsqueeze(-1))
    return boxes, best, per_class.transpose(1, 2)


class DetectorWithNMS(nn.Module):
    """(images, conf_threshold, iou_threshold) -> (predictions, detections (K, 7)).

    The selection of `sharp_ref.yolov7_nms` (official YOLOv7), so equal to it on the graph's own
    predictions: objectness > conf, best class, boxes shifted by class x DETECTOR_CLASS_OFFSET, one
    NonMaxSuppression that stops at `max_det` kept per image. It emits rows by batch, then by score
    (ties: lower anchor index first), so no sort follows. At 640 x 640 there are 25,200 candidates,
    below YOLOv7's 30,000 cap, so the graph needs no TopK.
    """

    def __init__(self, model: YOLOv7, max_det: int = DETECTOR_MAX_DETECTIONS):
        super().__init__()
        self.model = model
        self.register_buffer("max_det", torch.tensor([max_det], dtype=torch.int64), persistent=False)

    def forward(self, images: torch.Tensor, conf_threshold: torch.Tensor, iou_threshold: torch.Tensor):
        predictions = self.model(images)
        xy, wh = predictions[..., 0:2], predictions[..., 2:4]
        boxes = torch.cat((xy - wh / 2, xy + wh / 2), -1)
        obj = predictions[..., 4]
        scores = predictions[..., 4:5] if predictions.shape[-1] == 6 else predictions[..., 5:] * predictions[..., 4:5]
        best, cls = scores.max(-1)
        best = torch.where(obj > conf_threshold, best, torch.zeros_like(best))  # YOLOv7 filters objectness first
        shifted = boxes + cls.unsqueeze(-1).to(boxes.dtype) * DETECTOR_CLASS_OFFSET
        sel = OrtNonMaxSuppression.apply(shifted, best.unsqueeze(1), self.max_det, iou_threshold, conf_threshold)
        b, i = sel[:, 0], sel[:, 2]
        flat = b * boxes.shape[1] + i
        box = boxes.reshape(-1, 4).index_select(0, flat)
        score = best.reshape(-1).index_select(0, flat)
        label = cls.reshape(-1).index_select(0, flat)
        det = torch.cat((b.unsqueeze(1).to(box.dtype), box, score.unsqueeze(1), label.unsqueeze(1).to(box.dtype)), 1)
        return predictions, det


def numpy_detections(predictions: np.ndarray, conf_threshold: float, iou_threshold: float) -> np.ndarray:
    """The reference NMS (`sharp_ref.yolov7_nms`) in the NMS graph's layout: (K, 7)
    [batch, x1, y1, x2, y2, score, class]."""
    found = yolov7_nms.non_max_suppression(torch.from_numpy(np.asarray(predictions, np.float32)),
                                           conf_threshold, iou_threshold)
    rows = [torch.cat((torch.full((len(d), 1), float(b)), d), 1) for b, d in enumerate(found)]
    return torch.cat(rows).numpy().astype(np.float32) if rows else np.zeros((0, 7), np.float32)


def _widest_gap(values: np.ndarray, lo: float, hi: float, default: float) -> float:
    """The middle of the widest gap between `values` inside [lo, hi]: a threshold no value is near."""
    v = np.sort(np.concatenate([[lo, hi], values[(values > lo) & (values < hi)]]))
    if len(v) < 2:
        return default
    k = int(np.argmax(np.diff(v)))
    return float((v[k] + v[k + 1]) / 2)


def parity_thresholds(predictions: np.ndarray) -> tuple[float, float]:
    """(conf, iou) near the defaults but far from every score and same-class IoU of this sample, so the
    ONNX-vs-torch NMS comparison is not decided by fp32 noise at a threshold."""
    p = torch.from_numpy(predictions)
    boxes, best, per_class = class_scores(p)
    conf = _widest_gap(best.flatten().numpy(), DETECTOR_CONF_THRESHOLD - 0.1, DETECTOR_CONF_THRESHOLD + 0.2,
                       DETECTOR_CONF_THRESHOLD)
    ious = []
    cls = per_class.argmax(1)
    for b in range(p.shape[0]):
        idx = torch.nonzero(best[b] > conf).flatten()[:2000].numpy()
        bx, cl = boxes[b].numpy()[idx], cls[b].numpy()[idx]
        for j in range(len(idx)):
            same = cl[j + 1:] == cl[j]
            if same.any():
                ious.append(detection.box_iou(bx[j], bx[j + 1:][same]))
    iou = _widest_gap(np.concatenate(ious) if ious else np.zeros(0), DETECTOR_IOU_THRESHOLD - 0.15,
                      DETECTOR_IOU_THRESHOLD + 0.15, DETECTOR_IOU_THRESHOLD)
    return conf, iou


def _load(args) -> tuple[YOLOv7, dict, str, str]:
    """(unfused fp32 reference model, facts, weights sha or 'untrained', source text)."""
    weights = getattr(args, "detector_weights", None)
    if weights:
        ckpt = read_detector_checkpoint(Path(weights))
        model = model_from_checkpoint(ckpt)
        names = ckpt.names
        facts = {"variant": ckpt.variant, "form": ckpt.form, "checkpoint_fused": ckpt.fused,
                 "weights_dtype": str(ckpt.dtype).replace("torch.", ""), "weights_entry": ckpt.origin}
        sha = ckpt.sha256
        source = f"{Path(weights).name}: {ckpt.variant} {ckpt.form} form, nc={ckpt.nc}, {ckpt.origin}"
    else:
        variant = getattr(args, "detector_variant", None) or "yolov7-tiny"
        nc = len(H2O_OBJECTS) - 1
        model = build_yolov7(variant, nc, "deploy", seed=0)
        names = None
        facts = {"variant": variant, "form": "deploy", "checkpoint_fused": False, "weights_dtype": "float32",
                 "weights_entry": "deterministic initialisation"}
        sha = "untrained"
        source = f"{variant}: deterministic initialisation (seed 0), UNTRAINED"
    nc = model.nc
    if names is None:
        names = default_names(nc)
    model.names = names
    anchors = model.head.anchor_grid.reshape(3, 3, 2).tolist()
    facts.update({
        "class_names": names,
        "nc": nc,
        "class_names_match_h2o": names == list(H2O_OBJECTS[1:]),
        "graph_fused": True,
        "anchors_px": anchors,
        "strides": list(STRIDES),
        "letterbox": {"size": DETECTOR_INPUT_SIZE, "auto": False, "scaleup": True, "interpolation": "cv2.INTER_LINEAR",
                      "pad_split": "round(d/2 - 0.1) before, round(d/2 + 0.1) after", "channels": "RGB"},
        "predictions_layout": "cx, cy, w, h (input px), objectness, nc class scores; rows P3, P4, P5, then anchor, y, x",
        "nms": {"score": "objectness x best class score (objectness if nc = 1)", "class_aware": True,
                "max_detections": detection.MAX_DETECTIONS},
    })
    return model.eval(), facts, sha, source


def check_images() -> torch.Tensor:
    """The parity sample: a smooth synthetic frame and a hard-edged one, letterbox-sized."""
    return calibration_images(DETECTOR_INPUT_SIZE, seed=1)[[1, 3]].contiguous()


def build(args) -> list[ExportStage]:
    reference, facts, sha, source = _load(args)
    fused = copy.deepcopy(reference).fuse().eval()
    example = (torch.zeros(1, 3, DETECTOR_INPUT_SIZE, DETECTOR_INPUT_SIZE),)
    sample = check_images()

    def oracle(images: torch.Tensor) -> tuple[torch.Tensor]:
        return (reference(images),)

    stages = [ExportStage(
        contract=DETECTOR, module=DetectorGraph(fused), example_inputs=example, check_inputs=(sample,),
        weights=sha, source=source, reference=oracle, reference64=float64_twin(DetectorGraph(reference)),
        extra_facts=facts,
    )]
    if getattr(args, "detector_nms", False):
        with torch.no_grad():
            ref_pred = reference(sample)
        conf, iou = parity_thresholds(ref_pred.numpy())

        def nms_oracle(images, conf_t, iou_t):
            pred = reference(images)
            det = numpy_detections(pred.numpy(), float(conf_t), float(iou_t))
            return pred, torch.from_numpy(det)

        predict64 = float64_twin(DetectorGraph(reference))

        def nms_oracle64(images, conf_t, iou_t):
            (pred,) = predict64(images)
            return pred, torch.from_numpy(numpy_detections(pred.numpy(), float(conf_t), float(iou_t)).astype(np.float64))

        conf_t, iou_t = torch.tensor([conf]), torch.tensor([iou])
        stages.append(ExportStage(
            contract=DETECTOR_NMS, module=DetectorWithNMS(fused),
            example_inputs=(sample[:1], conf_t, iou_t), check_inputs=(sample, conf_t, iou_t),
            weights=sha, source=source, reference=nms_oracle, reference64=nms_oracle64, filename="detector_nms.onnx",
            extra_facts={**facts, "nms_in_graph": "onnxruntime NonMaxSuppression on class-shifted boxes (YOLOv7's "
                         f"class-aware rule), at most {DETECTOR_MAX_DETECTIONS} per image; thresholds are graph inputs",
                         "default_conf_threshold": DETECTOR_CONF_THRESHOLD,
                         "default_iou_threshold": DETECTOR_IOU_THRESHOLD},
        ))
    return stages
