"""sharp-run (onnxruntime) against the torch reference pipeline (same weights): per-frame outputs and action labels.

Stated tolerances, per element, for fp32 graphs run by two engines (sharp_models.md section 6) plus the
4-decimal rounding of frames.jsonl (5e-5):
  presence 1e-5; present flags identical; uv 2e-3 px; xyz 5e-3 mm (z ~ 500 mm: 1e-5 relative);
  object: same H2O id, box 1e-2 px (2-decimal rounding), score 1e-5;
  action logits -> probabilities 1e-5; action labels and sampled frames identical.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.cli import main
from runtime.core.intrinsics import Intrinsics
from sharp_ref.pipeline import ReferencePipeline, TorchDetector
from tests.model_fixtures import SAMPLE_CAM, SAMPLE_VIDEO, tiny_models

TOL_PRESENCE = 1e-5
TOL_UV_PX = 2e-3
TOL_XYZ_MM = 5e-3
TOL_PROBABILITY = 1e-5
TOL_BOX_PX = 1e-2  # frames.jsonl keeps 2 decimals of a box


def decode(video: Path, limit: int | None = None) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(video))
    frames = []
    while limit is None or len(frames) < limit:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    return frames


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def reference_frames(frames_rgb: list[np.ndarray], ref: ReferencePipeline) -> list:
    K = Intrinsics.from_json(SAMPLE_CAM).matrix()
    return [ref.frame(rgb, K) for rgb in frames_rgb]


def write_folder(folder: Path, frames_rgb: list[np.ndarray]) -> Path:
    folder.mkdir()
    for i, rgb in enumerate(frames_rgb):
        cv2.imwrite(str(folder / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))  # lossless
    return folder


def compare(frames_rgb: list[np.ndarray], out: Path, ref: ReferencePipeline, ref_frames: list | None = None
            ) -> dict[str, float]:
    """Assert per-frame and per-window parity; return the measured maxima."""
    ref_frames = ref_frames or reference_frames(frames_rgb, ref)
    got = read_jsonl(out / "frames.jsonl")
    assert len(got) == len(frames_rgb)
    worst = {"presence": 0.0, "uv": 0.0, "xyz": 0.0, "probability": 0.0}
    vectors = []
    for rgb, line, r in zip(frames_rgb, got, ref_frames):
        vectors.append(ref.vector(r, (rgb.shape[1], rgb.shape[0])))
        hands = [line["hands"]["left"], line["hands"]["right"]]
        presence = np.array([h["presence"] for h in hands])
        assert [h["present"] for h in hands] == r.present.tolist(), line["index"]
        uv = np.concatenate([np.array(h["uv"]) for h in hands])
        xyz = np.concatenate([np.array(h["xyz_mm"]) for h in hands])
        worst["presence"] = max(worst["presence"], float(np.abs(presence - r.presence).max()))
        worst["uv"] = max(worst["uv"], float(np.abs(uv - r.uv).max()))
        worst["xyz"] = max(worst["xyz"], float(np.abs(xyz - r.xyz_mm).max()))
        if r.box_xyxy is None:
            assert line["object"] is None
        else:
            worst["objects"] = worst.get("objects", 0) + 1
            assert line["object"]["label_id"] == r.object_id
            worst["box"] = max(worst.get("box", 0.0), float(np.abs(np.array(line["object"]["box_xyxy"]) - r.box_xyxy).max()))
            worst["score"] = max(worst.get("score", 0.0), abs(line["object"]["score"] - r.object_score))
    assert worst["presence"] <= TOL_PRESENCE and worst["uv"] <= TOL_UV_PX and worst["xyz"] <= TOL_XYZ_MM, worst
    assert worst.get("box", 0.0) <= TOL_BOX_PX and worst.get("score", 0.0) <= TOL_PRESENCE, worst
    actions = read_jsonl(out / "actions.jsonl")
    assert actions
    for a in actions:
        r = ref.action(vectors, a["start"], a["end"])
        assert a["frames"] == r.frames.tolist()
        assert a["label_id"] == r.label_id and a["name"] == r.name
        worst["probability"] = max(worst["probability"], abs(a["probability"] - r.probability))
    assert worst["probability"] <= TOL_PROBABILITY, worst
    return worst


@pytest.fixture(scope="module")
def tiny_reference():
    """The torch reference on every sample frame, computed once for the tests below."""
    tiny = tiny_models()
    ref = ReferencePipeline(pose=tiny.pose, action=tiny.action, depth=tiny.depth,
                            detector=TorchDetector(tiny.detector))
    frames = decode(SAMPLE_VIDEO)
    return tiny, ref, frames, reference_frames(frames, ref)


def test_tiny_pipeline_matches_reference_on_the_whole_sample(tmp_path, tiny_reference):
    tiny, ref, frames, ref_frames = tiny_reference
    out = tmp_path / "out"
    assert main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(tiny.models_dir),
                 "--out", str(out), "--window", "12", "--stride", "6"]) == 0
    worst = compare(frames, out, ref, ref_frames)
    assert worst["objects"] >= 1  # the object path was compared, not skipped
    assert len(read_jsonl(out / "actions.jsonl")) == 5  # 0-11, 6-17, 12-23, 18-29, closing 24-31
    print("tiny parity max |diff|:", worst)


def test_fused_graph_matches_reference(tmp_path, tiny_reference):
    tiny, ref, frames, ref_frames = tiny_reference
    out = tmp_path / "out"
    assert main([str(SAMPLE_VIDEO), "--intrinsics", str(SAMPLE_CAM), "--models", str(tiny.models_dir),
                 "--out", str(out), "--fused"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["models"]) == {"frame", "detector", "action"}
    print("fused parity max |diff|:", compare(frames, out, ref, ref_frames))


def test_masking_changes_the_answer(tmp_path, tiny_reference):
    """The parity above is not vacuous: without the depth mask the same pose net answers differently."""
    tiny, _, frames, ref_frames = tiny_reference
    frames, ref_frames = frames[:4], ref_frames[:4]
    out = tmp_path / "out"
    assert main([str(write_folder(tmp_path / "rgb", frames)), "--intrinsics", str(SAMPLE_CAM), "--models",
                 str(tiny.models_dir), "--out", str(out), "--no-depth"]) == 0
    unmasked = ReferencePipeline(pose=tiny.pose, action=tiny.action, depth=None, detector=TorchDetector(tiny.detector))
    unmasked_frames = reference_frames(frames, unmasked)
    compare(frames, out, unmasked, unmasked_frames)
    assert min(np.abs(m.uv - u.uv).max() for m, u in zip(ref_frames, unmasked_frames)) > 1.0


@pytest.mark.slow
def test_real_pose_network_matches_reference(tmp_path, exported, authors_checkpoints):
    """The full EffHandEgoNet3D and action transformer (authors'-format checkpoints) and the real
    YOLOv7-tiny (untrained) on 2 frames; depth is the tiny stand-in (DPT-Hybrid takes ~7 s a frame here)."""
    import argparse
    import shutil

    from export.detector import build as build_detector
    from export.writer import export_stage
    from sharp_ref.action_transformer import build_action_transformer
    from sharp_ref.effhandegonet3d import build_effhandegonet3d
    from sharp_ref.stages import ActionStage, PoseStage

    tiny = tiny_models()
    models = tmp_path / "models"
    models.mkdir()
    files = []
    for src, stage in ((exported, "pose"), (exported, "action"), (tiny.models_dir, "depth")):
        doc = json.loads((src / "manifest.json").read_text())
        entry = next(e for e in doc["files"] if e["stage"] == stage)
        shutil.copyfile(src / entry["file"], models / entry["file"])
        files.append(entry)
    (detector,) = build_detector(argparse.Namespace(detector_weights=None, detector_variant="yolov7-tiny",
                                                    detector_nms=False))
    detector.simplify = False  # onnxsim costs time here and is covered by the detector's own tests
    files.append(export_stage(detector, models, log=lambda *a, **k: None).manifest_entry())
    (models / "manifest.json").write_text(json.dumps({**doc, "files": files}))
    frames = decode(SAMPLE_VIDEO, 2)
    folder = write_folder(tmp_path / "rgb", frames)
    out = tmp_path / "out"
    assert main([str(folder), "--intrinsics", str(SAMPLE_CAM), "--models", str(models), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["models"]["pose"]["untrained"] is False
    pose_net, _ = build_effhandegonet3d(authors_checkpoints["pose"])
    action_net, _ = build_action_transformer(authors_checkpoints["action"])
    ref = ReferencePipeline(pose=PoseStage(pose_net), action=ActionStage(action_net), depth=tiny.depth,
                            detector=TorchDetector(detector.module))  # the fused weights the graph holds
    worst = compare(frames, out, ref)
    assert set(summary["models"]) == {"depth", "pose", "detector", "action"}
    print("real pose parity max |diff|:", worst)


def test_authors_object_rule_matches_reference(tmp_path, tiny_reference):
    tiny, _, frames, _ = tiny_reference
    frames = frames[:4]
    out = tmp_path / "out"
    assert main([str(write_folder(tmp_path / "rgb", frames)), "--intrinsics", str(SAMPLE_CAM), "--models",
                 str(tiny.models_dir), "--out", str(out), "--object-rule", "authors"]) == 0
    ref = ReferencePipeline(pose=tiny.pose, action=tiny.action, depth=tiny.depth,
                            detector=TorchDetector(tiny.detector, rule="authors"))
    assert compare(frames, out, ref)["objects"] >= 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stages"]["detector"] == "detector.onnx (object rule: authors)"
