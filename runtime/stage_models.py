"""The model set of one run: every stage it needs opened, checked against the contract and, per --verify,
canary-verified before the first frame, so a bad models folder is one error line and not a failure mid-run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from runtime.core import contract as C
from runtime.core.cpu import available_cpus
from runtime.core.facts import DEFAULT_THRESHOLD, DEFAULT_THRESHOLD_U8, DPT_HYBRID, FRAME_VECTOR_LAYOUT
from runtime.engines.base import EngineOptions
from runtime.models import ActionModel, DepthModel, DetectorModel, FusedFrameModel, PoseModel
from runtime.session import RuntimeModelError, StageSession, open_stage, read_manifest
from runtime.validated_cpu import cpu_check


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
    return [f"mask threshold {threshold:.4f} ({DEFAULT_THRESHOLD_U8}/255) was tuned for {DPT_HYBRID}; "
            f"re-tune it (--threshold) for the {backend} depth backend"]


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
