"""Export accepts correct graphs of real-scale weights: bounds follow fp32 noise, not fixed numbers.

Two cases a fixed absolute tolerance refused: an official-format YOLOv7 whose boxes run to ~1,800 px (a
0.8 px difference there is 5e-4 of the size), and a pose checkpoint written by `sharp-train pose` with its
default recipe at full size (z up to thousands of mm, heatmaps whose fp32 noise exceeds 1e-5).
"""

from __future__ import annotations

import argparse

import pytest
import torch

from export import detector as D
from export.writer import export_stage, run_onnx
from sharp_ref.yolov7 import build_yolov7
from sharp_ref.yolov7_init import calibration_images
from tests.test_detector import official_classes, write_released


def show(result) -> None:
    for name, f in result.parity_fields.items():
        print(f"[parity] {result.stage}.{name}: error {f['error']:.3g}, torch fp32 noise "
              f"{f['torch_fp32_noise']:.3g}, bound {f['bound']:.3g}")


@pytest.mark.slow
def test_yolov7_with_boxes_up_to_1800_px_exports(tmp_path):
    model = build_yolov7("yolov7", 80, "deploy", seed=0)
    with torch.no_grad():  # the P5 level predicts (2 sigmoid(4))^2 x anchor: boxes of up to ~1,770 px
        b = model.head.m[-1].bias.view(model.head.na, -1)
        b[:, 2:4] += 4.0
    with official_classes() as classes:
        write_released(tmp_path / "yolov7.pt", model.half(), classes)
    (stage,) = D.build(argparse.Namespace(detector_weights=tmp_path / "yolov7.pt", detector_variant="yolov7-tiny",
                                          detector_nms=False))
    result = export_stage(stage, tmp_path, log=lambda *_: None)
    show(result)
    x = calibration_images(640, seed=9)[[3]].contiguous()
    pred = run_onnx(result.path, {"images": x.numpy()})["predictions"]
    assert pred[..., 2:4].max() > 1500  # the scale the fixed 0.1 px tolerance failed on
    f = result.parity_fields
    assert f["predictions.size"]["error"] <= f["predictions.size"]["bound"] < 1e-3  # relative: < 1.8 px at 1,800 px
    assert f["predictions.scores"]["bound"] < 1e-4 and f["predictions.centre"]["bound"] < 0.05  # px


@pytest.mark.slow
def test_pose_trained_by_sharp_train_with_default_recipe_exports(tmp_path):
    from export.pose import build
    from sharp_ref.training.synthetic_h2o import make_synthetic_h2o
    from sharp_ref.training.train_pose import PoseTrainConfig, build_pose_model, train_pose

    data = tmp_path / "h2o"
    make_synthetic_h2o(data, {"train": 4, "val": 2, "test": 1}, {"train": 1, "val": 1, "test": 1}, seed=2)
    cfg = PoseTrainConfig(data=data, out=tmp_path / "run", epochs=1, batch_size=4, show_progress=False, threads=2)
    assert (cfg.input_size, cfg.optimizer, cfg.lr, cfg.momentum, cfg.trunk) == (512, "sgd", 0.1, 0.9,
                                                                               "efficientnet_v2_s")
    train_pose(cfg)  # one SGD step at full size, the authors' recipe otherwise
    weights = tmp_path / "run" / "checkpoint_best.pth"
    trained = torch.load(weights, weights_only=True)
    init = build_pose_model().state_dict()
    moved = [k for k, v in trained.items() if v.is_floating_point() and not torch.equal(v, init[k])]
    assert len(moved) > 100  # the SGD step really changed the network
    (stage,) = build(argparse.Namespace(pose_weights=weights, backbone_weights=None))
    result = export_stage(stage, tmp_path / "models", log=lambda *_: None)
    show(result)
    assert not result.untrained and all(f["error"] <= f["bound"] for f in result.parity_fields.values())
    assert result.parity_fields["heatmaps"]["torch_fp32_noise"] > 0
