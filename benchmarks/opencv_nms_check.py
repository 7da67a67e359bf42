"""Why the runtime's NMS is onnxruntime's kernel, not OpenCV's: agreement with the reference and speed.

    python benchmarks/opencv_nms_check.py

Needs the export extra (torch, for the reference `sharp_ref.yolov7_nms`). Prints, for 4,000 same-class
box pairs whose real IoU is 0.45 +- 1e-5, how many pairs OpenCV's `cv2.dnn.NMSBoxesBatched` and the
runtime decide differently from the reference, then both kernels' time on sharp-bench's synthetic
25,000-candidate predictions.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch

from runtime.bench_postprocess import LAYOUTS, synthetic_predictions
from runtime.core import detection, nms
from runtime.core.facts import DETECTOR_IOU_THRESHOLD, DETECTOR_MAX_DETECTIONS
from sharp_ref import yolov7_nms


def opencv_keep(cands: np.ndarray, iou: float = DETECTOR_IOU_THRESHOLD) -> np.ndarray:
    """OpenCV's batched NMS on (n, 6) candidates: (x, y, w, h) rectangles, class ids, cut to 300."""
    xywh = np.concatenate([cands[:, :2], cands[:, 2:4] - cands[:, :2]], 1).astype(np.float64)
    keep = cv2.dnn.NMSBoxesBatched(xywh, cands[:, 4], cands[:, 5].astype(np.int32), 0.0, iou)
    return np.asarray(keep, np.int64).ravel()[:DETECTOR_MAX_DETECTIONS]


def boundary_pairs(pairs: int = 4000, seed: int = 0) -> tuple[int, int]:
    rng = np.random.default_rng(seed)
    cv_wrong = runtime_wrong = 0
    for _ in range(pairs):
        x, d = rng.uniform(0, 600), rng.uniform(0.5, 1.5)
        inter = 10 - d
        length = inter / DETECTOR_IOU_THRESHOLD - 10 + inter + rng.normal(0, 1e-5)  # union = inter / IoU, unit heights
        cls = int(rng.integers(0, 8))
        p = np.zeros((1, 2, 13), np.float32)
        p[0, 0, :5] = [x + 5, 50.5, 10, 1, 0.9]
        p[0, 1, :5] = [x + d + length / 2, 50.5, length, 1, 0.9]
        p[0, 0, 5 + cls], p[0, 1, 5 + cls] = 1.0, 0.9
        (want,) = yolov7_nms.non_max_suppression(torch.from_numpy(p))
        (got,) = detection.non_max_suppression(p)
        cv_wrong += len(opencv_keep(detection.candidates(p[0]))) != len(want)
        runtime_wrong += not np.array_equal(got, want.numpy())
    return cv_wrong, runtime_wrong


def best_ms(fn, runs: int = 5) -> float:
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return min(times)


def main() -> None:
    torch.set_num_threads(1)
    cv_wrong, runtime_wrong = boundary_pairs()
    print(f"pairs at IoU {DETECTOR_IOU_THRESHOLD}: OpenCV disagrees with the reference on {cv_wrong} of 4000, "
          f"the runtime on {runtime_wrong}")
    for layout in LAYOUTS:
        p = synthetic_predictions(25000, layout)
        cands = detection.candidates(p[0])
        cols = detection.candidate_columns(p[0])
        boxes = detection.nms_boxes(cols)
        cv_ms = best_ms(lambda: opencv_keep(cands), runs=3)
        ort_ms = best_ms(lambda: nms.greedy_nms(boxes, cols[4], DETECTOR_IOU_THRESHOLD, DETECTOR_MAX_DETECTIONS), 20)
        print(f"{layout}: {len(cands)} candidates, OpenCV NMSBoxesBatched {cv_ms:.1f} ms, "
              f"onnxruntime NonMaxSuppression {ort_ms:.2f} ms (kernel only, best of runs)")


if __name__ == "__main__":
    main()
