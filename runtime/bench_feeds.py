"""Valid inputs of each stage for timing (`sharp-bench`, `sharp-bench --compare-torch`), one function a stage.

Built by the stage's own input builder (`runtime.core.stage_inputs`) from a seeded synthetic H2O-sized frame
and the H2O camera, so a benchmark feeds what `sharp-run` feeds; each batch-dimension input is repeated
`batch` times. A network's cost does not depend on its pixel values (NMS does, and is timed separately by
`runtime.bench_postprocess`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from runtime.core import contract as C
from runtime.core import stage_inputs
from runtime.core.facts import DEFAULT_THRESHOLD, H2O_FRAME_SIZE, H2O_INTRINSICS
from runtime.core.frame_vector import synthetic_clips

Feeds = dict[str, np.ndarray]
# Inputs whose first dimension is the contract's batch (the thresholds are (1,) and are not repeated).
BATCHED = frozenset(t.name for c in (*C.STAGES.values(), C.DETECTOR_NMS) for t in c.inputs if t.shape[0] == C.B)


def synthetic_frame(seed: int = 0, size: tuple[int, int] = H2O_FRAME_SIZE) -> np.ndarray:
    """A seeded (H, W, 3) uint8 RGB frame: smooth shapes over noise, so resizing does real work."""
    rng = np.random.default_rng(seed)
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = 127 + 100 * np.sin(xx[..., None] / (37.0 + 11 * np.arange(3)) + yy[..., None] / 53.0)
    return np.clip(base + rng.normal(0, 12, (h, w, 3)), 0, 255).astype(np.uint8)


def h2o_camera() -> np.ndarray:
    i = H2O_INTRINSICS
    return np.array([[i["fx"], 0, i["cx"]], [0, i["fy"], i["cy"]], [0, 0, 1]], np.float64)


def batched(feeds: Feeds, batch: int) -> Feeds:
    """Each batch-dimension input repeated `batch` times (the threshold inputs are (1,) and stay)."""
    return {k: (np.repeat(v, batch, axis=0) if k in BATCHED else v) for k, v in feeds.items()}


def depth(facts: dict, input_names: Sequence[str], batch: int = 1, seed: int = 0) -> Feeds:
    return batched(stage_inputs.depth_inputs(synthetic_frame(seed), facts), batch)


def pose(facts: dict, input_names: Sequence[str], batch: int = 1, seed: int = 0) -> Feeds:
    """The frame, and a depth map at DPT-Hybrid's output size whose near half is kept by the mask."""
    rng = np.random.default_rng(seed)
    depth_map = rng.random((1, 1, 384, 384), dtype=np.float32) * np.float32(50.0)
    return batched(stage_inputs.pose_inputs(synthetic_frame(seed), depth_map, h2o_camera(), DEFAULT_THRESHOLD, facts),
                   batch)


def frame(facts: dict, input_names: Sequence[str], batch: int = 1, seed: int = 0) -> Feeds:
    return batched(stage_inputs.frame_inputs(synthetic_frame(seed), h2o_camera(), DEFAULT_THRESHOLD, facts), batch)


def detector(facts: dict, input_names: Sequence[str], batch: int = 1, seed: int = 0) -> Feeds:
    feeds, _ = stage_inputs.detector_inputs(synthetic_frame(seed), facts, tuple(input_names))
    return batched(feeds, batch)


def action(facts: dict, input_names: Sequence[str], batch: int = 1, seed: int = 0) -> Feeds:
    return {"frames": synthetic_clips(batch, seed)}
