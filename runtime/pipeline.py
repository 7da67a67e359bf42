"""The streaming pipeline: per frame depth -> masked pose -> 3D hands and the object, per window the action.

Frames flow through one at a time and are dropped after use; the only state that grows with time is
bounded: the 135-number frame vectors of frames a pending window still needs (at most one window's
worth), and fixed-size latency statistics. So memory stays flat on arbitrarily long inputs.
"""

from __future__ import annotations

import platform
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from runtime import package_version
from runtime.core import contract as C
from runtime.core.cpu import available_cpus
from runtime.core.facts import DEFAULT_THRESHOLD, DPT_HYBRID, FRAME_VECTOR_LAYOUT, HANDS, JOINTS_PER_HAND
from runtime.core.frame_vector import frame_vector, sample_indices
from runtime.core.intrinsics import Intrinsics, IntrinsicsError
from runtime.engines.base import EngineOptions
from runtime.light import FrameSchedule
from runtime.models import (
    ActionModel,
    ActionResult,
    DepthModel,
    DetectedObject,
    DetectorModel,
    FusedFrameModel,
    Hands,
    PoseModel,
    no_depth,
)
from runtime.outputs import ACTIONS_NAME, FRAMES_NAME, SUMMARY_NAME, VIDEO_NAME, OutputSet
from runtime.progress import Progress
from runtime.session import RuntimeModelError, StageSession, open_stage, read_manifest
from runtime.sources import FrameSource
from runtime.validated_cpu import cpu_check
from runtime.windows import DEFAULT_STRIDE, DEFAULT_WINDOW, FixedSegments, Segment, SlidingWindows

RESERVOIR = 2048  # latency samples kept per stage for percentiles (memory stays bounded)


@dataclass
class RunConfig:
    models_dir: Path
    out_dir: Path
    provider: str = "cpu"
    threads: int | None = None  # None: the CPUs this process may use
    fused: bool = False
    no_depth: bool = False
    render: bool = False
    window: int = DEFAULT_WINDOW
    stride: int = DEFAULT_STRIDE
    segments: list[Segment] | None = None
    threshold: float | None = None  # None: the pose file's default
    force_aspect: bool = False
    progress: bool = False
    object_rule: str = "best"
    every: int = 1  # light mode: run the per-frame networks on every K-th frame, hold the rest
    action_only: bool = False  # light mode: run them only on frames an action window samples
    engine_options: EngineOptions | None = None  # precision hint and cache folder (runtime.engines)
    on_progress: Callable[[int], None] | None = None  # called with the frames done after each frame (sharp-batch)


class LatencyStats:
    """Count, mean, min, max exactly; percentiles from a fixed-size, seeded reservoir sample."""

    def __init__(self, seed: int = 0) -> None:
        self.n = 0
        self.total = 0.0
        self.min = float("inf")
        self.max = 0.0
        self.sample: list[float] = []
        self._rng = random.Random(seed)

    def add(self, ms: float) -> None:
        self.n += 1
        self.total += ms
        self.min = min(self.min, ms)
        self.max = max(self.max, ms)
        if len(self.sample) < RESERVOIR:
            self.sample.append(ms)
        else:
            j = self._rng.randrange(self.n)
            if j < RESERVOIR:
                self.sample[j] = ms

    def as_dict(self) -> dict:
        if not self.n:
            return {"count": 0}
        s = np.asarray(self.sample)
        return {"count": self.n, "mean_ms": self.total / self.n, "min_ms": self.min, "max_ms": self.max,
                "p50_ms": float(np.percentile(s, 50)), "p95_ms": float(np.percentile(s, 95))}


@dataclass
class StageModels:
    """The loaded stages; `pose` xor `fused` runs the hands, `depth` may be None (no masking)."""

    sessions: dict[str, StageSession]
    action: ActionModel
    pose: PoseModel | None = None
    depth: DepthModel | None = None
    fused: FusedFrameModel | None = None
    detector: DetectorModel | None = None
    notes: list[str] = field(default_factory=list)
    verification: dict = field(default_factory=dict)  # mode and per-file verdicts of the on-device check
    cpu_check: dict = field(default_factory=dict)  # runtime.validated_cpu.cpu_check of the sessions


def verify_sessions(sessions: dict[str, StageSession], models_dir: Path, provider: str, mode: str) -> dict:
    """Run the canary of every session that `mode` selects (runtime.verify); raises RuntimeModelError on failure."""
    from runtime.verify import check_file, failure_message, needs_verification

    files = []
    for sess in sessions.values():
        precision = sess.metadata.get(C.META_PRECISION, "fp32")
        reduced = sess.reduced_precision  # OpenVINO bf16 on an fp32 file: a variant in all but the file
        label = f"{provider}-{sess.engine['inference_precision']}" if reduced else provider
        if not needs_verification(mode, "reduced" if reduced else precision, label):
            continue
        check = check_file(sess.run, sess.manifest_entry, models_dir, label, judge=sess.judge)
        if not check.ok:
            hint = " (or run this engine with --precision-hint f32)" if reduced else ""
            raise RuntimeModelError(failure_message(check) + hint)
        files.append(check.as_dict())
    return {"mode": mode, "files": files,
            "note": "every file checked passed its canary" if files else "no file needed checking in this mode"}


def load_models(models_dir: Path, provider: str = "cpu", threads: int | None = None, fused: bool = False,
                no_depth: bool = False, threshold: float | None = None, object_rule: str = "best",
                verify: str = "auto", engine_options: EngineOptions | None = None) -> StageModels:
    """Open and check every stage the run needs; raises RuntimeModelError naming the first problem.

    `verify` (auto, always, never): which files re-run their canary here before the first frame.
    `engine_options`: precision hint and compiled-model cache folder for the engine (runtime.engines).
    """
    models_dir = Path(models_dir)
    threads = available_cpus() if threads is None else threads
    manifest = read_manifest(models_dir)
    have = {e.get("stage") for e in manifest.entries.values()}

    def open_(stage: str) -> StageSession:
        return open_stage(models_dir, stage, manifest, provider, threads, options=engine_options)

    sessions: dict[str, StageSession] = {}
    notes: list[str] = []
    pose = depth = frame = detector = None
    if fused:
        if "frame" not in have:
            raise RuntimeModelError(f"--fused needs frame.onnx in {models_dir} (export it with sharp-export --frame)")
        sessions["frame"] = open_("frame")
        frame = FusedFrameModel(sessions["frame"], threshold)
        notes.extend(threshold_notes(frame.depth_backend, frame.threshold))
    else:
        if "pose" not in have:
            raise RuntimeModelError(f"{models_dir} has no pose stage (export it with sharp-export --stages pose)")
        sessions["pose"] = open_("pose")
        pose = PoseModel(sessions["pose"], threshold)
        if no_depth:
            notes.append("--no-depth: no depth stage run; the pose net saw unmasked frames")
        elif "depth" in have:
            sessions["depth"] = open_("depth")
            depth = DepthModel(sessions["depth"])
            notes.extend(threshold_notes(depth.backend, pose.threshold))
        else:
            raise RuntimeModelError(
                f"{models_dir} has no depth stage: export it (sharp-export --stages depth), or pass --no-depth "
                "to run the pose net on unmasked frames"
            )
    if "action" not in have:
        raise RuntimeModelError(f"{models_dir} has no action stage (export it with sharp-export --stages action)")
    sessions["action"] = open_("action")
    action = ActionModel(sessions["action"])
    layout = {k: tuple(v) for k, v in FRAME_VECTOR_LAYOUT.items()}
    if action.layout != layout or action.clip_length < 1:
        raise RuntimeModelError(
            f"{sessions['action'].path.name}: frame vector layout {action.layout} differs from this runtime's "
            f"{layout}; re-export the action stage or update sharp-edge"
        )
    if "detector" in have:
        sessions["detector"] = open_("detector")
        detector = DetectorModel(sessions["detector"], object_rule)
    else:
        notes.append("no detector stage in the models folder: no object, object label 0 in every frame vector")
    verification = verify_sessions(sessions, models_dir, provider, verify)
    return StageModels(sessions=sessions, action=action, pose=pose, depth=depth, fused=frame,
                       detector=detector, notes=notes, verification=verification, cpu_check=cpu_check(sessions))


def threshold_notes(backend: str, threshold: float) -> list[str]:
    """The paper tuned t = 120/255 for DPT-Hybrid's maps; say so when another backend runs with it."""
    if backend == DPT_HYBRID or abs(threshold - DEFAULT_THRESHOLD) > 1e-9:
        return []
    return [f"mask threshold {threshold:.4f} ({round(DEFAULT_THRESHOLD * 255)}/255) was tuned for {DPT_HYBRID}; "
            f"re-tune it (--threshold) for the {backend} depth backend"]


def engine_summary(sessions: dict[str, StageSession], options: EngineOptions | None = None) -> dict:
    """The engine, its version, the device and the precision actually used, and what the cache did per file."""
    engines = [sess.engine for sess in sessions.values()]
    first = engines[0] if engines else {}
    caches = {sess.path.name: sess.engine.get("cache") for sess in sessions.values() if sess.engine.get("cache")}
    return {"name": first.get("name"), "version": first.get("version"), "device": first.get("device"),
            "inference_precision": {s: sess.engine.get("inference_precision") for s, sess in sessions.items()},
            "precision_hint": options.precision_hint if options else None, "cache": caches or None}


def cache_note(sessions: dict[str, StageSession]) -> str | None:
    """One line on the compiled-model cache, for engines that have one: reused, written, or why none."""
    caches = [(sess.path.name, sess.engine["cache"]) for sess in sessions.values() if sess.engine.get("cache")]
    if not caches:
        return None
    by_state: dict[str, list[str]] = {}
    for name, c in caches:
        by_state.setdefault(c["state"], []).append(name)
    parts = [f"{state} for {', '.join(names)}" for state, names in by_state.items()]
    where = next((c["dir"] for _, c in caches if c.get("dir")), None)
    root = str(Path(where).parent) if where else next(c.get("reason", "") for _, c in caches)
    return f"compiled-model cache {'; '.join(parts)} ({root})"


class Camera:
    """The user's intrinsics at each frame size met (scaled from the calibrated size when they differ)."""

    def __init__(self, intrinsics: Intrinsics, force_aspect: bool = False) -> None:
        self.base = intrinsics
        self.force_aspect = force_aspect
        self._by_size: dict[tuple[int, int], Intrinsics] = {}

    def at(self, width: int, height: int) -> Intrinsics:
        key = (width, height)
        if key not in self._by_size:
            self._by_size[key] = self.base.scaled_to(width, height, force=self.force_aspect)
        return self._by_size[key]


def undistorted_xyz(hands: Hands, cam: Intrinsics) -> np.ndarray:
    """Camera-space joints with lens distortion removed: z * undistort(uv) (the graph lifts with a pinhole)."""
    if cam.dist is None or not any(cam.dist):
        return hands.xyz_mm
    normalised = cv2.undistortPoints(hands.uv.reshape(-1, 1, 2).astype(np.float64), cam.matrix(),
                                     cam.dist_coeffs()).reshape(-1, 2)
    z = hands.z_mm.astype(np.float64)
    return np.stack([normalised[:, 0] * z, normalised[:, 1] * z, z], axis=-1).astype(np.float32)


def frame_record(index: int, timestamp: float, hands: Hands, xyz_mm: np.ndarray,
                 obj: DetectedObject | None) -> dict:
    def r(a: np.ndarray, nd: int = 4) -> list:
        return np.round(a.astype(np.float64), nd).tolist()

    record: dict = {"index": index, "timestamp": round(float(timestamp), 6), "hands": {}}
    for h, name in enumerate(HANDS):
        j = slice(h * JOINTS_PER_HAND, (h + 1) * JOINTS_PER_HAND)
        record["hands"][name] = {
            "presence": round(float(hands.presence[h]), 6),
            "present": bool(hands.present[h]),
            "uv": r(hands.uv[j]),
            "xyz_mm": r(xyz_mm[j]),
        }
    record["object"] = None if obj is None else {
        "box_xyxy": r(obj.box_xyxy, 2), "label_id": obj.object_id, "name": obj.name, "score": round(obj.score, 6),
    }
    return record


def action_record(seg: Segment, frames: np.ndarray, result: ActionResult, source: str, truncated: bool) -> dict:
    record = {
        "start": seg.start, "end": seg.end, "source": source, "frames": frames.tolist(),
        "label_id": result.label_id, "h2o_action_label": result.label_id + 1, "name": result.name,
        "probability": round(result.probability, 6),
        "top5": [{"label_id": i, "name": n, "probability": round(p, 6)} for i, n, p in result.top5],
    }
    if seg.id is not None:
        record["segment_id"] = seg.id
    if seg.label is not None:
        record["gt_h2o_action_label"] = seg.label
    if truncated:
        record["truncated"] = True
    return record


def versions() -> dict[str, str]:
    return {"sharp-edge": package_version(), "onnxruntime": ort.__version__, "numpy": np.__version__,
            "opencv": cv2.__version__, "python": platform.python_version()}


class Pipeline:
    """Runs one source through the models into an OutputSet; `run` returns the summary it wrote."""

    def __init__(self, models: StageModels, camera: Camera, config: RunConfig) -> None:
        self.models = models
        self.camera = camera
        self.config = config
        self.latency: dict[str, LatencyStats] = {}
        self.vectors: dict[int, np.ndarray] = {}
        self.peak_vectors = 0
        self.actions_done = 0
        self.last_action: tuple[Segment, ActionResult] | None = None

    def camera_for(self, frame, width: int, height: int, where: str) -> Intrinsics:
        """The intrinsics at this frame's size, checked on every frame by the rule a folder of images gets:
        scaled when the aspect ratio holds, an error otherwise. A video frame coded at another size than
        OpenCV hands over (it rescales mid-stream size changes to the first size) is checked at that size."""
        try:
            if frame.coded_size is not None and frame.coded_size != (width, height):
                self.camera.at(*frame.coded_size)
            return self.camera.at(width, height)
        except IntrinsicsError as err:
            coded = (f" (coded at {frame.coded_size[0]}x{frame.coded_size[1]}, decoded as {width}x{height})"
                     if frame.coded_size not in (None, (width, height)) else "")
            raise IntrinsicsError(f"frame {frame.index}{coded}: {err.problem}", where) from None

    def _timed(self, stage: str, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        self.latency.setdefault(stage, LatencyStats()).add((time.perf_counter() - t0) * 1000.0)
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
        held: tuple[Hands, DetectedObject | None, int] | None = None
        self.computed = 0
        sizes: set[tuple[int, int]] = set()
        coded_sizes: set[tuple[int, int]] = set()  # sizes the video was coded at, where they can be read
        n = 0
        started = time.perf_counter()
        decode_t0 = time.perf_counter()
        try:
            for frame in source:
                self.latency.setdefault("decode", LatencyStats()).add((time.perf_counter() - decode_t0) * 1000.0)
                t_frame = time.perf_counter()
                h, w = frame.rgb.shape[:2]
                sizes.add((w, h))
                if frame.coded_size is not None:
                    coded_sizes.add(frame.coded_size)
                cam = self.camera_for(frame, w, h, source.description)
                if held is None or schedule.compute(frame.index, first=held is None):
                    K = cam.matrix()
                    hands = self.hands(frame.rgb, K)
                    obj = self._timed("detector", self.models.detector, frame.rgb) if self.models.detector else None
                    held = (hands, obj, frame.index)
                    self.computed += 1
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
                for seg in scheduler.add(frame.index):
                    self._emit(seg, actions_out, mode, truncated=False)
                if video is not None:
                    self._timed("render", video.write, frame.rgb, hands, obj, self.caption())
                self.peak_vectors = max(self.peak_vectors, len(self.vectors))
                keep_from = scheduler.earliest_needed()
                for i in [i for i in self.vectors if i < keep_from]:
                    del self.vectors[i]
                self.latency.setdefault("frame_total", LatencyStats()).add((time.perf_counter() - t_frame) * 1000.0)
                n += 1
                progress.update(n)
                if cfg.on_progress is not None:
                    cfg.on_progress(n)
                decode_t0 = time.perf_counter()
            for seg in scheduler.finish():
                self._emit(seg, actions_out, mode, truncated=mode == "segments")
        finally:
            progress.close()
            source.close()
            if video is not None:
                video.close()
        wall = time.perf_counter() - started
        if n == 0:
            from runtime.sources import SourceError

            raise SourceError(f"{source.description}: no frames could be read")
        summary = self.summary(source, n, wall, sizes, scheduler, video)
        summary["light_mode"] = {**schedule.describe(), "frames_computed": self.computed, "frames_held": n - self.computed}
        summary["coded_frame_sizes"] = [list(c) for c in sorted(coded_sizes)]  # [] where the codec hides them
        summary["outputs"] = [*outputs.names, SUMMARY_NAME]  # what this run wrote; nothing else in --out is its
        outputs.write_json(SUMMARY_NAME, summary)
        return summary

    def _emit(self, seg: Segment, out, mode: str, truncated: bool) -> None:
        frames, result = self.classify(seg)
        out.write(action_record(seg, frames, result, mode, truncated))
        self.actions_done += 1
        self.last_action = (seg, result)

    def summary(self, source: FrameSource, n: int, wall: float, sizes: set, scheduler, video) -> dict:
        cfg = self.config
        m = self.models
        sessions = m.sessions
        untrained = {s: sess.untrained for s, sess in sessions.items()}
        frame_stage = "fused frame.onnx (depth + mask + pose)" if m.fused else (
            "depth.onnx + pose.onnx" if m.depth else "pose.onnx without depth (no masking)")
        windows: dict = {"mode": "segments" if cfg.segments is not None else "sliding"}
        if cfg.segments is None:
            windows.update(window=cfg.window, stride=cfg.stride)
        else:
            windows.update(requested=len(cfg.segments), truncated=len(scheduler.truncated),
                           skipped_beyond_input=[[s.start, s.end] for s in scheduler.skipped])
        frame_sizes = sorted(sizes)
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
            "intrinsics": {f"{w}x{h}": self.camera.at(w, h).to_dict() for w, h in frame_sizes},
            "frames": n,
            "actions": self.actions_done,
            "windows": windows,
            "wall_s": wall,
            "frames_per_second": n / wall if wall > 0 else None,
            "latency": {s: st.as_dict() for s, st in self.latency.items()},
            "peak_frame_vectors_held": self.peak_vectors,
            "rendered": None if video is None else {"file": VIDEO_NAME, "frames": video.frames, "codec": "mp4v"},
            "verification": m.verification,
            "notes": m.notes + (["UNTRAINED model(s): outputs are meaningless"] if any(untrained.values()) else []),
            "cpu_check": m.cpu_check,
        }
