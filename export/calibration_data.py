"""Frames and per-stage input feeds for int8 calibration and for measuring a variant's drift from fp32.

Torch-free (numpy, OpenCV, onnxruntime). Frames are sampled evenly from a video or an image folder and
split in two: most calibrate the quantizer, every `HELD_OUT_EVERY`-th is held out, so the drift written
to the manifest is measured on frames the quantizer never saw. Each stage's feeds are built the way the
runtime builds them (same resize, same intrinsics handling), and a downstream stage is fed what the fp32
upstream graph produces, so a stage's drift is its own and not inherited.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.core import stage_inputs
from runtime.core.facts import (
    CLIP_LENGTH,
    DEFAULT_THRESHOLD,
    DEPTH_INPUT_SIZE,
    H2O_INTRINSICS,
)
from runtime.core.frame_vector import frame_vector, sample_indices, synthetic_clips
from runtime.core.intrinsics import Intrinsics
from runtime.sources import SourceError, open_source

DEFAULT_FRAMES = 16
HELD_OUT_EVERY = 4  # of 16 sampled frames, 12 calibrate and 4 measure drift
SYNTHETIC_SEED = 0

Feeds = dict[str, np.ndarray]


class CalibrationDataError(ValueError):
    """The calibration input cannot give the frames asked for; the message names it and says why."""


@dataclass(frozen=True)
class CalibrationFrames:
    """RGB uint8 frames sampled from one source, split into calibration and held-out (drift) frames."""

    source: str
    calibration: list[np.ndarray]
    held_out: list[np.ndarray]

    @property
    def frame_size(self) -> tuple[int, int]:
        h, w = self.calibration[0].shape[:2]
        return w, h


def even_indices(count: int, n: int) -> list[int]:
    """n frame indices spread evenly over 0..count-1 (all of them when count <= n)."""
    if count <= n:
        return list(range(count))
    return sorted({int(round(i)) for i in np.linspace(0, count - 1, n)})


def _count_frames(spec: str) -> int:
    source = open_source(spec)
    try:
        return sum(1 for _ in source)
    finally:
        source.close()


def read_frames(path: str | Path, n: int = DEFAULT_FRAMES) -> list[np.ndarray]:
    """n RGB uint8 frames taken evenly from a video file or an image folder (`runtime.sources`)."""
    if n < 2:
        raise CalibrationDataError(f"--calib-frames must be at least 2 (calibration + drift), got {n}")
    spec = str(path)
    try:
        source = open_source(spec)
        count = source.frame_count
        if not count or source.kind == "video":  # container frame counts can be off: count by decoding
            source.close()
            count = _count_frames(spec)
            source = open_source(spec)
        wanted = set(even_indices(count, n))
        frames = [f.rgb for f in source if f.index in wanted]
        source.close()
    except SourceError as e:
        raise CalibrationDataError(f"calibration data: {e}") from None
    if len(frames) < 2:
        raise CalibrationDataError(f"calibration data {spec}: {len(frames)} frame(s), need at least 2")
    sizes = {f.shape for f in frames}
    if len(sizes) > 1:
        raise CalibrationDataError(f"calibration data {spec}: frames differ in size ({sorted(sizes)})")
    return frames


def split_frames(frames: Sequence[np.ndarray], source: str, every: int = HELD_OUT_EVERY) -> CalibrationFrames:
    """Every `every`-th frame (at least one) is held out for drift; the rest calibrate."""
    held = [f for i, f in enumerate(frames) if i % every == every - 1] or [frames[-1]]
    calib = [f for i, f in enumerate(frames) if i % every != every - 1 and f is not held[-1]] or [frames[0]]
    return CalibrationFrames(source=source, calibration=calib, held_out=held)


def load_calibration_frames(path: str | Path, n: int = DEFAULT_FRAMES) -> CalibrationFrames:
    return split_frames(read_frames(path, n), str(path))


# --- camera -------------------------------------------------------------------------------------------
def camera(intrinsics_path: str | Path | None, frame_size: tuple[int, int]) -> Intrinsics:
    """The camera of the calibration frames: cam.json when given, else H2O cam4; scaled to the frames."""
    cam = (Intrinsics.from_json(intrinsics_path) if intrinsics_path is not None
           else Intrinsics(**{k: H2O_INTRINSICS[k] for k in ("fx", "fy", "cx", "cy", "width", "height")}))
    return cam.scaled_to(*frame_size)


# --- per-stage feeds -----------------------------------------------------------------------------------
def depth_feeds(frames: Sequence[np.ndarray], facts: dict | None = None) -> list[Feeds]:
    """depth.onnx `image` as the runtime makes it (`runtime.core.stage_inputs`): the file's size and resize
    rule from its facts (any backend), or DPT-Hybrid's 384x384 PIL bilinear squash when they give no size."""
    return [stage_inputs.depth_inputs(f, facts) for f in frames]


def fallback_depth(frame: np.ndarray) -> np.ndarray:
    """A stand-in depth map when no fp32 depth graph is at hand: the frame's grey level at 384x384.

    On egocentric footage (hands lit, nearer and brighter than the table) it keeps roughly the hands,
    which is enough to set activation ranges; the drift measured with it is not the deployed figure.
    """
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey, (DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE), interpolation=cv2.INTER_AREA)
    return small.astype(np.float32)[None, None] / np.float32(255.0)


def pose_feeds(frames: Sequence[np.ndarray], depth_maps: Sequence[np.ndarray], cam: Intrinsics,
               threshold: float = DEFAULT_THRESHOLD, facts: dict | None = None) -> list[Feeds]:
    """pose.onnx inputs as the runtime makes them; depth maps shaped (1,1,h,w) or (1,h,w)."""
    if len(frames) != len(depth_maps):
        raise ValueError(f"{len(frames)} frames but {len(depth_maps)} depth maps")
    K = cam.matrix()
    return [stage_inputs.pose_inputs(f, d, K, threshold, facts) for f, d in zip(frames, depth_maps)]


def frame_feeds(frames: Sequence[np.ndarray], cam: Intrinsics, threshold: float = DEFAULT_THRESHOLD,
                facts: dict | None = None) -> list[Feeds]:
    """frame.onnx inputs (the fused graph makes its own depth) as the runtime makes them."""
    K = cam.matrix()
    return [stage_inputs.frame_inputs(f, K, threshold, facts) for f in frames]


def clip_indices(num_frames: int, num_clips: int) -> list[np.ndarray]:
    """Clips of CLIP_LENGTH frame indices: the runtime's uniform sampling over the frames, rotated by k."""
    base = sample_indices(num_frames, CLIP_LENGTH)
    return [(base + k) % num_frames for k in range(num_clips)]


def action_feeds(pose_outputs: Sequence[dict[str, np.ndarray]], frame_size: tuple[int, int],
                 num_clips: int | None = None) -> list[Feeds]:
    """action.onnx `frames` from pose outputs (uv px, z mm) of consecutive sampled frames, no object."""
    vectors = np.stack([frame_vector(o["uv"][0], o["z"][0], frame_size) for o in pose_outputs])
    clips = clip_indices(len(vectors), num_clips or len(vectors))
    return [{"frames": vectors[idx][None]} for idx in clips]


def synthetic_action_feeds(num_clips: int, seed: int = SYNTHETIC_SEED) -> list[Feeds]:
    """Seeded clips in the value ranges real frame vectors have (`runtime.core.frame_vector.synthetic_clips`),
    for when no pose outputs are at hand."""
    return [stage_inputs.action_inputs(clip) for clip in synthetic_clips(num_clips, seed)]


def detector_feeds(frames: Sequence[np.ndarray], facts: dict | None = None,
                   graph_inputs: tuple[str, ...] = ("images",)) -> list[Feeds]:
    """detector.onnx inputs as the runtime makes them: the letterbox to 640x640, RGB / 255 (and the NMS
    graph's thresholds when `graph_inputs` names them)."""
    return [stage_inputs.detector_inputs(f, facts, graph_inputs)[0] for f in frames]


# --- running graphs ------------------------------------------------------------------------------------
def session(model: bytes | str | Path, threads: int = 2):
    """A CPU onnxruntime session on `threads` intra-op threads (quiet logs)."""
    from runtime.core.ort_session import ort_session

    return ort_session(model, threads)


def run_all(model: bytes | str | Path, feeds: Sequence[Feeds], threads: int = 2) -> list[dict[str, np.ndarray]]:
    """Every feed through one session, batch 1: outputs by name."""
    sess = session(model, threads)
    names = [o.name for o in sess.get_outputs()]
    return [dict(zip(names, sess.run(names, f))) for f in feeds]


class FeedReader:
    """onnxruntime's CalibrationDataReader protocol (get_next / rewind) over a list of feeds."""

    def __init__(self, feeds: Sequence[Feeds]) -> None:
        self.feeds = list(feeds)
        self._it: Iterator[Feeds] = iter(self.feeds)

    def get_next(self) -> Feeds | None:
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = iter(self.feeds)

    def __len__(self) -> int:
        return len(self.feeds)

