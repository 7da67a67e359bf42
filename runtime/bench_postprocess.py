"""`sharp-bench`'s detector post-processing timing: the runtime's NMS and box mapping on synthetic
predictions with N candidates above the confidence threshold.

Two layouts bracket the cost. `yolo_grid`: boxes on YOLOv7's three stride grids at 640 x 640, as a
detector that fires everywhere emits them; the 300 cap ends the pass after a few hundred candidates.
`clustered`: every candidate piled on 25 objects, so fewer than 300 survive and the kernel compares
every candidate with the kept boxes before it (its worst case).
"""

from __future__ import annotations

import time

import numpy as np

from runtime.bench import summarise, time_calls
from runtime.core import detection
from runtime.core.facts import (
    DETECTOR_CONF_THRESHOLD,
    DETECTOR_INPUT_SIZE,
    DETECTOR_IOU_THRESHOLD,
    H2O_FRAME_SIZE,
    H2O_OBJECTS,
)

LAYOUTS = ("yolo_grid", "clustered")
GRID_STRIDES = (8, 16, 32)  # a YOLOv7-like layout for synthetic data (real files carry theirs in metadata)
ANCHORS_PER_CELL = 3
CLUSTERS = 25
DEFAULT_CANDIDATES = 25000


def _grid_rows(rng: np.random.Generator) -> np.ndarray:
    """(25200, 4) cx, cy, w, h: one box per anchor slot, sizes spread around each level's scale."""
    rows = []
    for stride in GRID_STRIDES:
        cells = DETECTOR_INPUT_SIZE // stride
        yy, xx = np.mgrid[0:cells, 0:cells]
        for _ in range(ANCHORS_PER_CELL):
            centre = (np.stack([xx.ravel(), yy.ravel()], 1) + rng.uniform(-0.5, 1.5, (cells * cells, 2))) * stride
            size = stride * np.exp(rng.uniform(np.log(1.5), np.log(12.0), (cells * cells, 2)))
            rows.append(np.concatenate([centre, size], 1))
    return np.concatenate(rows)


def _clustered_rows(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) cx, cy, w, h jittered around CLUSTERS objects, and each row's object."""
    centre = rng.uniform(40, DETECTOR_INPUT_SIZE - 40, (CLUSTERS, 2))
    size = rng.uniform(20, 120, (CLUSTERS, 2))
    k = rng.integers(0, CLUSTERS, n)
    wh = size[k] * np.exp(rng.normal(0, 0.12, (n, 2)))
    return np.concatenate([centre[k] + rng.normal(0, 0.09, (n, 2)) * wh, wh], 1), k


def synthetic_predictions(candidates: int = DEFAULT_CANDIDATES, layout: str = "yolo_grid",
                          nc: int = len(H2O_OBJECTS) - 1, seed: int = 0) -> np.ndarray:
    """(1, rows, 5+nc) decoded predictions with exactly `candidates` rows scoring above the default
    confidence threshold (in `yolo_grid`, the other rows of the 25,200-row grid score below it)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose from {', '.join(LAYOUTS)}")
    rng = np.random.default_rng(seed)
    if layout == "yolo_grid":
        boxes = _grid_rows(rng)
        if candidates > len(boxes):
            extra = boxes[rng.integers(0, len(boxes), candidates - len(boxes))]
            boxes = np.concatenate([boxes, extra * rng.uniform(0.9, 1.1, extra.shape)])
        cls = rng.integers(0, nc, len(boxes))
        passing = np.zeros(len(boxes), bool)
        passing[rng.permutation(len(boxes))[:candidates]] = True
    else:
        boxes, objects = _clustered_rows(rng, candidates)
        cls = objects % nc
        passing = np.ones(len(boxes), bool)
    rows = len(boxes)
    scores = rng.uniform(0.0, 0.2, (rows, nc))
    scores[np.arange(rows), cls] = rng.uniform(0.5, 1.0, rows)
    obj = np.where(passing, rng.uniform(0.6, 1.0, rows), rng.uniform(0.0, DETECTOR_CONF_THRESHOLD, rows))
    return np.concatenate([boxes, obj[:, None], scores], 1).astype(np.float32)[None]


def cpu_ms(fn, runs: int) -> list[float]:
    """This thread's CPU time per call in ms: on a shared machine, what the call costs without the
    time it waited for a core (the kernel runs on the calling thread)."""
    out = []
    for _ in range(runs):
        t = time.thread_time_ns()
        fn()
        out.append((time.thread_time_ns() - t) / 1e6)
    return out


def measure(candidates: int, warmup: int, runs: int, min_seconds: float = 0.0) -> dict:
    """Time `detection.detect_postprocess` (NMS + mapping to a 1280 x 720 frame) on each layout: wall
    time (min / median / p95) and the calling thread's CPU time (median)."""
    _, box = detection.letterbox(np.zeros((H2O_FRAME_SIZE[1], H2O_FRAME_SIZE[0], 3), np.uint8))
    out = {"candidates": candidates, "kernel": "onnxruntime NonMaxSuppression (class-shifted boxes, stops at 300)",
           "iou_threshold": DETECTOR_IOU_THRESHOLD, "conf_threshold": DETECTOR_CONF_THRESHOLD, "layouts": {}}
    for layout in LAYOUTS:
        p = synthetic_predictions(candidates, layout)
        passed = len(detection.candidates(p[0]))
        (kept,) = detection.detect_postprocess(p, [box])
        times = time_calls(lambda: detection.detect_postprocess(p, [box]), warmup, runs, min_seconds)
        row = summarise(times, 1)
        row.pop("items_per_s", None)
        row["cpu_median_ms"] = float(np.median(cpu_ms(lambda: detection.detect_postprocess(p, [box]), runs)))
        out["layouts"][layout] = {**row, "rows": p.shape[1], "above_threshold": passed, "kept": len(kept)}
    return out
