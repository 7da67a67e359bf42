"""The streaming pipeline: per frame depth -> masked pose -> 3D hands and the object, per window the action.

Frames flow through one at a time and are dropped after use; the only state that grows with time is
bounded: the 135-number frame vectors of frames a pending window still needs (at most one window's
worth), and fixed-size latency statistics. So memory stays flat on arbitrarily long inputs.
The model set is `runtime.stage_models`, the records written `runtime.records`, the summary
`runtime.run_summary`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.camera import Camera, undistorted_xyz
from runtime.core.frame_vector import frame_vector, sample_indices
from runtime.engines.base import EngineOptions
from runtime.light import FrameSchedule
from runtime.models import ActionResult, DetectedObject, Hands, no_depth
from runtime.outputs import ACTIONS_NAME, FRAMES_NAME, SUMMARY_NAME, VIDEO_NAME, JsonlWriter, OutputSet
from runtime.progress import Progress
from runtime.records import action_record, frame_record
from runtime.run_summary import RunTally, run_summary
from runtime.sources import Frame, FrameSource, SourceError
from runtime.stage_models import StageModels
from runtime.windows import DEFAULT_STRIDE, DEFAULT_WINDOW, FixedSegments, Segment, SlidingWindows

# The hands and object last computed, and the frame they were computed on (held over in a light mode).
Held = tuple[Hands, DetectedObject | None, int]


@dataclass
class RunConfig:
    """How one input is run; the models, camera and outputs are given to the Pipeline beside it."""

    models_dir: Path  # reported in the summary
    provider: str = "cpu"  # as requested, reported in the summary (the sessions are opened already)
    threads: int | None = None  # None: the CPUs this process may use
    render: bool = False
    window: int = DEFAULT_WINDOW
    stride: int = DEFAULT_STRIDE
    segments: list[Segment] | None = None
    progress: bool = False
    object_rule: str = "best"  # reported in the summary (the detector applies it)
    every: int = 1  # light mode: run the per-frame networks on every K-th frame, hold the rest
    action_only: bool = False  # light mode: run them only on frames an action window samples
    engine_options: EngineOptions | None = None  # precision hint and cache folder (runtime.engines)
    on_progress: Callable[[int], None] | None = None  # called with the frames done after each frame (sharp-batch)


class Pipeline:
    """Runs one source through the models into an OutputSet; `run` returns the summary it wrote."""

    def __init__(self, models: StageModels, camera: Camera, config: RunConfig) -> None:
        self.models = models
        self.camera = camera
        self.config = config
        self.tally = RunTally()
        self.vectors: dict[int, np.ndarray] = {}
        self.last_action: tuple[Segment, ActionResult] | None = None

    def _timed(self, stage: str, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        self.tally.time(stage, (time.perf_counter() - t0) * 1000.0)
        return out

    def hands(self, rgb: np.ndarray, K: np.ndarray) -> Hands:
        m = self.models
        if m.fused is not None:
            return self._timed("frame", m.fused, rgb, K)
        depth = self._timed("depth", m.depth, rgb) if m.depth is not None else no_depth()
        return self._timed("pose", m.pose, rgb, depth, K)

    def classify(self, seg: Segment) -> tuple[np.ndarray, ActionResult]:
        offsets = sample_indices(seg.length, self.models.action.clip_length, "uniform")
        frames = seg.start + offsets
        clip = np.stack([self.vectors[int(i)] for i in frames])
        return frames, self._timed("action", self.models.action, clip)

    def caption(self) -> str:
        if self.last_action is None:
            return "action: (first window pending)"
        seg, res = self.last_action
        return f"{res.name} {res.probability:.2f} (frames {seg.start}-{seg.end})"

    def run(self, source: FrameSource, outputs: OutputSet) -> dict:
        cfg = self.config
        frames_out = outputs.jsonl(FRAMES_NAME)
        actions_out = outputs.jsonl(ACTIONS_NAME)
        video = None
        if cfg.render:
            from runtime.render import AnnotatedVideo

            video = AnnotatedVideo(outputs.reserve(VIDEO_NAME), source.fps)
        scheduler = FixedSegments(cfg.segments) if cfg.segments is not None else SlidingWindows(cfg.window, cfg.stride)
        mode = "segments" if cfg.segments is not None else "window"
        progress = Progress(source.frame_count, enabled=cfg.progress)
        schedule = FrameSchedule(cfg.every, cfg.action_only, clip_length=self.models.action.clip_length,
                                 window=cfg.window, stride=cfg.stride, segments=cfg.segments,
                                 frame_count=source.frame_count)
        tally = self.tally
        held: Held | None = None
        started = time.perf_counter()
        decode_t0 = time.perf_counter()
        try:
            for frame in source:
                tally.time("decode", (time.perf_counter() - decode_t0) * 1000.0)
                t_frame = time.perf_counter()
                held = self._frame(frame, source.description, held, schedule, frames_out)
                for seg in scheduler.add(frame.index):
                    self._emit(seg, actions_out, mode, truncated=False)
                if video is not None:
                    self._timed("render", video.write, frame.rgb, held[0], held[1], self.caption())
                tally.peak_vectors = max(tally.peak_vectors, len(self.vectors))
                keep_from = scheduler.earliest_needed()
                for i in [i for i in self.vectors if i < keep_from]:
                    del self.vectors[i]
                tally.time("frame_total", (time.perf_counter() - t_frame) * 1000.0)
                tally.frames += 1
                progress.update(tally.frames)
                if cfg.on_progress is not None:
                    cfg.on_progress(tally.frames)
                decode_t0 = time.perf_counter()
            for seg in scheduler.finish():
                self._emit(seg, actions_out, mode, truncated=mode == "segments")
        finally:
            progress.close()
            source.close()
            if video is not None:
                video.close()
        tally.wall_s = time.perf_counter() - started
        if tally.frames == 0:
            raise SourceError(f"{source.description}: no frames could be read")
        summary = run_summary(self.models, self.camera, cfg, source, tally, scheduler, schedule, video,
                              outputs.names)
        outputs.write_json(SUMMARY_NAME, summary)
        return summary

    def _frame(self, frame: Frame, where: str, held: Held | None, schedule: FrameSchedule,
               frames_out: JsonlWriter) -> Held:
        """One frame: its hands and object (computed, or held over in a light mode), its frame vector and
        its record; returns what the next frames may hold."""
        h, w = frame.rgb.shape[:2]
        self.tally.sizes.add((w, h))
        if frame.coded_size is not None:
            self.tally.coded_sizes.add(frame.coded_size)
        cam = self.camera.for_frame(frame, w, h, where)
        if held is None or schedule.compute(frame.index, first=held is None):
            hands = self.hands(frame.rgb, cam.matrix())
            obj = self._timed("detector", self.models.detector, frame.rgb) if self.models.detector else None
            held = (hands, obj, frame.index)
            self.tally.computed += 1
        hands, obj, held_from = held
        xyz = undistorted_xyz(hands, cam)
        self.vectors[frame.index] = frame_vector(
            hands.uv, hands.z_mm, (w, h), None if obj is None else obj.box_xyxy,
            0 if obj is None else obj.object_id)
        record = frame_record(frame.index, frame.timestamp, hands, xyz, obj)
        if held_from != frame.index:
            record["held_from"] = held_from
        record["held"] = held_from != frame.index
        frames_out.write(record)
        return held

    def _emit(self, seg: Segment, out: JsonlWriter, mode: str, truncated: bool) -> None:
        frames, result = self.classify(seg)
        out.write(action_record(seg, frames, result, mode, truncated))
        self.tally.actions += 1
        self.last_action = (seg, result)
