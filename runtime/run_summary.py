"""summary.json: what a run did and with what (versions, engine, models, camera, windows, timings), so that a
result can be judged and reproduced from its folder alone.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np
import onnxruntime as ort

from runtime import package_version
from runtime.core.cpu import available_cpus
from runtime.engines.base import EngineOptions
from runtime.latency import LatencyStats
from runtime.light import FrameSchedule
from runtime.outputs import SUMMARY_NAME, VIDEO_NAME
from runtime.session import StageSession
from runtime.sources import FrameSource
from runtime.stage_models import StageModels
from runtime.windows import FixedSegments, SlidingWindows

if TYPE_CHECKING:
    from runtime.camera import Camera
    from runtime.pipeline import RunConfig
    from runtime.render import AnnotatedVideo


@dataclass
class RunTally:
    """What a run counts as it goes, all of it bounded in size: the summary reports it."""

    latency: dict[str, LatencyStats] = field(default_factory=dict)
    frames: int = 0
    computed: int = 0  # frames the per-frame networks ran on (the rest held, in a light mode)
    actions: int = 0
    peak_vectors: int = 0
    sizes: set[tuple[int, int]] = field(default_factory=set)
    coded_sizes: set[tuple[int, int]] = field(default_factory=set)  # where the codec lets them be read
    wall_s: float = 0.0

    def time(self, stage: str, ms: float) -> None:
        self.latency.setdefault(stage, LatencyStats()).add(ms)


def versions() -> dict[str, str]:
    return {"sharp-edge": package_version(), "onnxruntime": ort.__version__, "numpy": np.__version__,
            "opencv": cv2.__version__, "python": platform.python_version()}


def engine_summary(sessions: dict[str, StageSession], options: EngineOptions | None = None) -> dict:
    """The engine, its version, the device and the precision actually used, and what the cache did per file."""
    engines = [sess.engine for sess in sessions.values()]
    first = engines[0] if engines else {}
    caches = {sess.path.name: sess.engine.get("cache") for sess in sessions.values() if sess.engine.get("cache")}
    shapes = {s: sess.engine["shapes"] for s, sess in sessions.items() if "shapes" in sess.engine}  # OpenVINO
    return {"name": first.get("name"), "version": first.get("version"), "device": first.get("device"),
            "inference_precision": {s: sess.engine.get("inference_precision") for s, sess in sessions.items()},
            "precision_hint": options.precision_hint if options else None, "cache": caches or None,
            "compiled_shapes": shapes or None}


def _windows(cfg: RunConfig, scheduler: FixedSegments | SlidingWindows) -> dict:
    windows: dict = {"mode": "segments" if cfg.segments is not None else "sliding"}
    if cfg.segments is None:
        windows.update(window=cfg.window, stride=cfg.stride)
    else:
        windows.update(requested=len(cfg.segments), truncated=len(scheduler.truncated),
                       skipped_beyond_input=[[s.start, s.end] for s in scheduler.skipped])
    return windows


def run_summary(models: StageModels, camera: Camera, cfg: RunConfig, source: FrameSource, tally: RunTally,
                scheduler: FixedSegments | SlidingWindows, schedule: FrameSchedule, video: AnnotatedVideo | None,
                outputs: list[str]) -> dict:
    """The summary of a finished run; `outputs` are the files it wrote besides summary.json itself."""
    m = models
    sessions = m.sessions
    untrained = {s: sess.untrained for s, sess in sessions.items()}
    frame_stage = "fused frame.onnx (depth + mask + pose)" if m.fused else (
        "depth.onnx + pose.onnx" if m.depth else "pose.onnx without depth (no masking)")
    frame_sizes = sorted(tally.sizes)
    n, wall = tally.frames, tally.wall_s
    return {
        "format": "sharp-run summary",
        "versions": versions(),
        "provider": {"requested": cfg.provider,
                     "per_stage": {s: sess.providers for s, sess in sessions.items()},
                     "threads": cfg.threads if cfg.threads is not None else available_cpus()},
        "engine": engine_summary(sessions, cfg.engine_options),
        "models": {s: sess.describe() for s, sess in sessions.items()},
        "models_dir": str(cfg.models_dir),
        "untrained": any(untrained.values()),
        "untrained_stages": sorted(s for s, u in untrained.items() if u),
        "stages": {"frame": frame_stage,
                   "detector": f"{sessions['detector'].path.name} (object rule: {cfg.object_rule})"
                   if m.detector else None,
                   "action": "action.onnx"},
        "threshold": (m.fused or m.pose).threshold,
        "depth_backend": m.fused.depth_backend if m.fused else (m.depth.backend if m.depth else None),  # 1.1
        "resize": {"depth": m.fused.depth_resample if m.fused else (m.depth.resample if m.depth else None),
                   "pose": (m.fused or m.pose).resample},
        "input": source.describe(),
        "frame_sizes": [list(s) for s in frame_sizes],
        "intrinsics": {f"{w}x{h}": camera.at(w, h).to_dict() for w, h in frame_sizes},
        "frames": n,
        "actions": tally.actions,
        "windows": _windows(cfg, scheduler),
        "wall_s": wall,
        "frames_per_second": n / wall if wall > 0 else None,
        "latency": {s: st.as_dict() for s, st in tally.latency.items()},
        "peak_frame_vectors_held": tally.peak_vectors,
        "rendered": None if video is None else {"file": VIDEO_NAME, "frames": video.frames, "codec": "mp4v"},
        "verification": m.verification,
        "notes": m.notes + (["UNTRAINED model(s): outputs are meaningless"] if any(untrained.values()) else []),
        "cpu_check": m.cpu_check,
        "light_mode": {**schedule.describe(), "frames_computed": tally.computed, "frames_held": n - tally.computed},
        "coded_frame_sizes": [list(c) for c in sorted(tally.coded_sizes)],  # [] where the codec hides them
        "outputs": [*outputs, SUMMARY_NAME],  # what this run wrote; nothing else in --out is its
    }
