"""Training and evaluation end to end on the synthetic H2O-layout set (CPU, reduced pose input).

Pose learning runs the real loop (data, authors' loss, decoding, metrics, checkpoints) with the
documented test stand-ins: input 64 (heatmaps 16x16), `trunk="tiny"` instead of EfficientNetV2-S and
AdamW (SGD on the authors' loss needs their scale: thousands of steps). It fits 8 frames, so the val
list is the training list. The action model is the real one on the real recipe (AdamW 1e-3).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from runtime.core.facts import DEFAULT_THRESHOLD
from sharp_ref import h2o
from sharp_ref.action_transformer import build_action_transformer
from sharp_ref.effhandegonet3d import EffHandEgoNet3D
from sharp_ref.training import BEST_NAME, LAST_NAME, read_metrics, save_best, step_lr
from sharp_ref.training.cli import eval_main, train_main
from sharp_ref.training.losses import SharpPoseLoss, iou_loss
from sharp_ref.training.synthetic_h2o import make_synthetic_h2o
from sharp_ref.training.train_action import AUTHORS_MILESTONES as ACTION_MILESTONES
from sharp_ref.training.train_action import ActionTrainConfig, train_action
from sharp_ref.training.train_pose import AUTHORS_MILESTONES as POSE_MILESTONES
from sharp_ref.training.train_pose import PoseTrainConfig, build_pose_model, train_pose

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
POSE_EPOCHS = 18
POSE_LOSS_RATIO = 0.5  # final training loss at most 50% of the first epoch's
POSE_MPJPE_DROP_MM = 15.0  # synthetic val MPJPE (annotated hands) falls by at least this
ACTION_EPOCHS = 24
ACTION_MIN_ACCURACY = 0.9


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_train")
    make_synthetic_h2o(root, {"train": 8, "val": 4, "test": 2}, {"train": 6, "val": 3, "test": 1}, seed=1)
    return root


@pytest.fixture(scope="module")
def fit_splits(synth, tmp_path_factory) -> Path:
    """Split lists where val = the 8 training frames (a fit test); action lists unchanged."""
    d = tmp_path_factory.mktemp("fit_splits")
    for name in ("pose_train.txt", "pose_test.txt", "action_train.txt", "action_val.txt", "action_test.txt"):
        shutil.copy(synth / name, d / name)
    shutil.copy(synth / "pose_train.txt", d / "pose_val.txt")
    return d


def pose_config(synth: Path, splits: Path, out: Path, epochs: int) -> PoseTrainConfig:
    return PoseTrainConfig(data=synth, splits=splits, out=out, input_size=64, trunk="tiny", optimizer="adamw", lr=3e-3,
                           epochs=epochs, batch_size=8, milestones=(), augment=False, hand_selection="gt",
                           cache_images=True, show_progress=False, threads=2)


@pytest.fixture(scope="module")
def pose_run(synth, fit_splits, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pose_run")
    train_pose(pose_config(synth, fit_splits, out, POSE_EPOCHS))
    return out


@pytest.fixture(scope="module")
def action_run(synth, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("action_run")
    train_action(ActionTrainConfig(data=synth, out=out, epochs=ACTION_EPOCHS, batch_size=8, show_progress=False,
                                   threads=2))
    return out


# --- loss and schedule -----------------------------------------------------------------------------
def test_iou_loss_worked_answer():
    t = torch.tensor([[[[1.0, 0.0]]]])
    assert float(iou_loss(t, t)) == pytest.approx(0.0, abs=1e-6)
    # inter 0.5, union 1 + 0.5 - 0.5 = 1 -> IoU 0.5
    assert float(iou_loss(torch.full_like(t, 0.5), t)) == pytest.approx(0.5, abs=1e-6)
    assert float(iou_loss(t[:0], t[:0])) == 0.0  # nothing selected: no NaN


def loss_inputs(right_predicted_present: bool):
    heatmaps = torch.full((1, 42, 1, 2), 0.5)
    target = torch.zeros(1, 42, 1, 2)
    target[:, :21, 0, 0] = 1.0  # left hand annotated, right absent
    left = torch.tensor([[0.0, 1.0]])
    right = torch.tensor([[0.0, 1.0]]) if right_predicted_present else torch.tensor([[1.0, 0.0]])
    z = torch.full((1, 42), 500.0)
    target_z = torch.zeros(1, 42)
    target_z[:, :21] = 400.0
    return heatmaps, left, right, z, target, torch.tensor([[1, 0]]), target_z


def test_pose_loss_worked_answers():
    ce_right, ce_wrong = math.log(1 + math.exp(-1)), math.log(1 + math.exp(1))
    # predicted == annotated: handedness (ce_right), IoU 0.5 on the left only, |500-400|/1000 on the left
    parts = SharpPoseLoss("predicted")(*loss_inputs(False))
    assert float(parts.handedness) == pytest.approx(ce_right, rel=1e-5)
    assert float(parts.heatmap) == pytest.approx(0.25, abs=1e-5)
    assert float(parts.z_m) == pytest.approx(0.05, rel=1e-5)
    assert float(parts.total) == pytest.approx(0.02 * ce_right + 0.98 * (0.25 + 0.3 * 0.05), rel=1e-5)
    # the right hand wrongly predicted present: the authors' selection trains it towards empty maps, z 0
    parts = SharpPoseLoss("predicted")(*loss_inputs(True))
    hand = (ce_right + ce_wrong) / 2
    assert float(parts.heatmap) == pytest.approx(0.5 * (0.5 + 1.0), abs=1e-5)
    assert float(parts.z_m) == pytest.approx(0.5 * (0.1 + 0.5), rel=1e-5)
    assert float(parts.total) == pytest.approx(0.02 * hand + 0.98 * (0.75 + 0.3 * 0.3), rel=1e-5)
    parts = SharpPoseLoss("gt")(*loss_inputs(True))
    assert float(parts.total) == pytest.approx(0.02 * hand + 0.98 * (0.25 + 0.3 * 0.05), rel=1e-5)


def test_lr_schedules_are_the_authors():
    assert [step_lr(0.1, e, POSE_MILESTONES, 0.5) for e in (0, 49, 50, 59, 60, 100, 300)] == pytest.approx(
        [0.1, 0.1, 0.05, 0.05, 0.025, 0.1 / 64, 0.1 / 64])
    assert [step_lr(1e-3, e, ACTION_MILESTONES, 0.5) for e in (499, 500, 699, 700, 1100)] == pytest.approx(
        [1e-3, 5e-4, 5e-4, 2.5e-4, 1e-3 / 16])


# --- pose ------------------------------------------------------------------------------------------
def test_pose_training_reduces_loss_and_mpjpe(pose_run):
    log = read_metrics(pose_run / "metrics.jsonl")
    assert [r["epoch"] for r in log] == list(range(POSE_EPOCHS))
    first, last = log[0], log[-1]
    assert last["train_total"] <= POSE_LOSS_RATIO * first["train_total"], (first["train_total"], last["train_total"])
    best = min(r["val_mpjpe"] for r in log)
    assert best <= first["val_mpjpe"] - POSE_MPJPE_DROP_MM, (first["val_mpjpe"], best)
    assert last["best_val_mpjpe"] == pytest.approx(best)
    assert last["val_handedness_acc"] >= 0.9


def test_pose_checkpoints_load_safely(pose_run):
    best = torch.load(pose_run / BEST_NAME, map_location="cpu", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in best.values())
    model = build_pose_model(64, trunk="tiny")
    model.load_state_dict(best, strict=True)
    last = torch.load(pose_run / LAST_NAME, map_location="cpu", weights_only=True)
    assert last["epoch"] == POSE_EPOCHS - 1 and set(last["model"]) == set(best)


def test_pose_checkpoint_is_the_authors_format(tmp_path):
    """checkpoint_best.pth of the 512 network: exactly the 862 manifest keys and shapes (sharp-export takes it)."""
    torch.manual_seed(0)
    path = save_best(EffHandEgoNet3D(), tmp_path)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    manifest = json.loads((SHARED / "reference" / "effhandegonet3d.json").read_text())
    assert list(sd) == list(manifest)
    assert all(list(sd[k].shape) == v["shape"] for k, v in manifest.items())


def test_pose_eval_torch_and_onnx_agree(pose_run, synth, fit_splits, tmp_path):
    from sharp_ref.masking import mask_from_depth
    from sharp_ref.stages import PoseStage
    from sharp_ref.training.evaluate import evaluate_pose_onnx, evaluate_pose_torch

    class SizedPoseStage(PoseStage):  # PoseStage masks at 512; the reduced test model takes 64
        def forward(self, image, depth, K, image_size, threshold):
            keep = mask_from_depth(depth, (image.shape[-2], image.shape[-1]), threshold)
            heatmaps, left, right, z = self.net((image * keep - self.mean) / self.std)
            from sharp_ref.geometry import lift, soft_argmax, to_pixels
            uv = to_pixels(soft_argmax(heatmaps), image_size)
            return heatmaps, torch.stack([left, right], 1), z, uv, lift(uv, z, K)

    model = build_pose_model(64, trunk="tiny")
    model.load_state_dict(torch.load(pose_run / BEST_NAME, weights_only=True))
    model.eval()
    onnx_path = tmp_path / "pose_small.onnx"
    inputs = (torch.rand(1, 3, 64, 64), torch.rand(1, 1, 384, 384), torch.eye(3)[None], torch.tensor([[1280.0, 720.0]]),
              torch.tensor([DEFAULT_THRESHOLD]))
    names = ["image", "depth", "K", "image_size", "threshold"]
    torch.onnx.export(SizedPoseStage(model).eval(), inputs, str(onnx_path), input_names=names,
                      output_names=["heatmaps", "handedness", "z", "uv", "xyz"], opset_version=17, dynamo=False,
                      dynamic_axes={n: {0: "batch"} for n in names[:4]})
    frames = h2o.read_pose_split(fit_splits / "pose_val.txt")
    for mask, tol in ((False, 1e-3), (True, 3.0)):  # masking differs on boundary pixels only
        t = evaluate_pose_torch(synth, frames, None, 64, "tiny", mask=mask, show_progress=False, model=model)
        o = evaluate_pose_onnx(synth, frames, onnx_path, mask=mask, show_progress=False)
        assert t["frames"] == o["frames"] == 8
        for hand in ("left", "right", "both"):
            assert o["mpjpe_annotated_mm"][hand] == pytest.approx(t["mpjpe_annotated_mm"][hand], abs=tol), (mask, hand)
        if not mask:
            assert o["handedness_accuracy"] == t["handedness_accuracy"]
            assert o["mpjpe_mm"] == pytest.approx(t["mpjpe_mm"], abs=tol, nan_ok=True)


def test_pose_cli_trains_resumes_and_evaluates(synth, fit_splits, tmp_path, capsys):
    run = ["pose", str(synth), "--splits", str(fit_splits), "--out", str(tmp_path), "--input-size", "64",
           "--trunk", "tiny", "--optimizer", "adamw", "--lr", "3e-3", "--batch-size", "8", "--max-train", "2",
           "--max-val", "2", "--quiet", "--threads", "2"]
    assert train_main(run + ["--epochs", "1"]) == 0
    assert train_main(run + ["--epochs", "2"]) == 0  # resumes from last.pth: runs epoch 1 only
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["epochs_run"] == 1 and summary["epoch"] == 1
    assert [r["epoch"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [0, 1]
    assert eval_main(["pose", str(synth), "--weights", str(tmp_path / BEST_NAME), "--input-size", "64",
                      "--trunk", "tiny", "--quiet"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["backend"] == "torch" and result["frames"] == 4
    assert set(result["mpjpe_mm"]) >= {"left", "right", "both"}


# --- action ----------------------------------------------------------------------------------------
def test_action_model_learns_the_separable_task(action_run):
    log = read_metrics(action_run / "metrics.jsonl")
    assert len(log) == ACTION_EPOCHS
    assert max(r["val_accuracy"] for r in log) >= ACTION_MIN_ACCURACY
    assert log[-1]["train_loss"] <= 0.5 * log[0]["train_loss"]
    model, tag = build_action_transformer(action_run / BEST_NAME)  # the authors' loader, strict
    assert tag != "untrained"


def test_action_resume_is_exact(synth, tmp_path):
    def cfg(out: Path, epochs: int) -> ActionTrainConfig:
        return ActionTrainConfig(data=synth, out=out, epochs=epochs, show_progress=False, threads=2)

    train_action(cfg(tmp_path / "a", 3))
    train_action(cfg(tmp_path / "b", 2))
    train_action(cfg(tmp_path / "b", 3))  # resumes from last.pth at epoch 2
    a = torch.load(tmp_path / "a" / LAST_NAME, weights_only=True)
    b = torch.load(tmp_path / "b" / LAST_NAME, weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert [r["epoch"] for r in read_metrics(tmp_path / "b" / "metrics.jsonl")] == [0, 1, 2]


def test_action_export_and_onnx_evaluation(action_run, synth, tmp_path, capsys):
    from export.cli import main as export_main

    assert export_main(["--stages", "action", "--out", str(tmp_path), "--action-weights", str(action_run / BEST_NAME)]) == 0
    capsys.readouterr()
    results = {}
    for flag, path in (("--weights", action_run / BEST_NAME), ("--onnx", tmp_path / "action.onnx")):
        assert eval_main(["action", str(synth), flag, str(path), "--quiet"]) == 0
        results[flag] = json.loads(capsys.readouterr().out)
    assert results["--onnx"]["top1_accuracy"] == results["--weights"]["top1_accuracy"] >= ACTION_MIN_ACCURACY
    assert results["--onnx"]["backend"] == "onnx" and results["--onnx"]["clips"] == 12
    sub = tmp_path / "action_labels.json"
    assert eval_main(["action", str(synth), "--onnx", str(tmp_path / "action.onnx"), "--split", "test",
                      "--submission", str(sub), "--quiet"]) == 0
    content = json.loads(sub.read_text())
    assert content["modality"] == "hand+obj"
    assert sorted(k for k in content if k != "modality") == ["1", "2", "3", "4"]
    assert all(1 <= v <= 36 for k, v in content.items() if k != "modality")


# --- CLI and depth cache ---------------------------------------------------------------------------
def test_cli_errors_are_one_message(synth, tmp_path, capsys):
    assert eval_main(["pose", str(synth), "--weights", str(tmp_path / "nope.pth"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sharp-eval: error:") and "nope.pth" in err[0]
    assert train_main(["pose", str(tmp_path), "--out", str(tmp_path / "run"), "--quiet"]) == 1
    assert "no pose split list" in capsys.readouterr().err
    assert eval_main(["action", str(synth), "--weights", str(tmp_path / "x.pth"), "--split", "test", "--quiet"]) == 1


def test_depth_cache_writes_authors_pngs_and_skips_done(synth, tmp_path):
    import cv2

    from sharp_ref.masking import quantise_depth
    from sharp_ref.training.depth_cache import main

    class FakeDepth(torch.nn.Module):  # any map of the contract's shape: larger = nearer
        def forward(self, image):
            return image[:, 0] * 3.0 + image[:, 1]

    onnx_path = tmp_path / "depth.onnx"
    torch.onnx.export(FakeDepth(), (torch.rand(1, 3, 384, 384),), str(onnx_path), input_names=["image"],
                      output_names=["depth"], opset_version=17, dynamo=False, dynamic_axes={"image": {0: "b"}})
    root = tmp_path / "data"
    shutil.copytree(synth / "subject3", root / "subject3")
    shutil.copy(synth / "pose_test.txt", root / "pose_test.txt")
    frames = h2o.read_pose_split(root / "pose_test.txt")
    for f in frames:
        (root / f.sibling(h2o.DEPTH_CACHE_DIR, ".png")).unlink()
    assert main([str(root), "--onnx", str(onnx_path), "--split", "test", "--quiet"]) == 0
    from runtime.core.resize import preprocess_depth
    from sharp_ref.h2o import read_rgb

    for f in frames:
        png = cv2.imread(str(root / f.sibling(h2o.DEPTH_CACHE_DIR, ".png")), cv2.IMREAD_UNCHANGED)
        x = preprocess_depth(read_rgb(root / f.rgb))
        expected = quantise_depth(x[0] * 3.0 + x[1])
        assert png.dtype == np.uint8 and png.shape == (384, 384)
        assert np.abs(png.astype(int) - expected.astype(int)).max() <= 1  # fp32 rounding at truncation ties
    mtime = [(root / f.sibling(h2o.DEPTH_CACHE_DIR, ".png")).stat().st_mtime_ns for f in frames]
    assert main([str(root), "--onnx", str(onnx_path), "--quiet"]) == 0  # every rgb frame: all done already
    assert mtime == [(root / f.sibling(h2o.DEPTH_CACHE_DIR, ".png")).stat().st_mtime_ns for f in frames]
    assert main([str(root), "--onnx", str(tmp_path / "missing.onnx"), "--quiet"]) == 1
