"""Detector stage: YOLOv7 / YOLOv7-tiny reference, official-format loading, pre/post-processing, export."""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import pickle
import sys
import types
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from export import detector as D
from export.writer import export_stage, run_onnx
from runtime.core import contract as C
from runtime.core import detection as R
from runtime.core.facts import DETECTOR_INPUT_SIZE, H2O_OBJECTS, LETTERBOX_PAD_VALUE
from sharp_ref.checkpoints import CheckpointError
from sharp_ref.yolov7 import build_yolov7, to_deploy
from sharp_ref.yolov7_head import decode_level
from sharp_ref.yolov7_init import calibration_images
from sharp_ref.yolov7_loading import describe_state_dict, model_from_checkpoint, read_detector_checkpoint

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "reference"
MANIFESTS = {("yolov7-tiny", f): SHARED / f"yolov7_tiny_{f}.json" for f in ("training", "deploy")}
MANIFESTS.update({("yolov7", f): SHARED / f"yolov7_{f}.json" for f in ("training", "deploy")})
BOX_TOL, SCORE_TOL = 0.1, 1e-3  # px, and objectness / class scores

torch.set_num_threads(2)


def split_diff(a: torch.Tensor | np.ndarray, b: torch.Tensor | np.ndarray) -> tuple[float, float]:
    """(max |diff| on boxes in px, max |diff| on scores)."""
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return float(d[..., :4].max()), float(d[..., 4:].max())


# --- Stand-in official files -------------------------------------------------------------------------
# Classes with the official module paths, so torch.save writes the same GLOBALs an official file has.
# They carry no official code: the module trees are ours, re-labelled.
_OFFICIAL = {"models.common": ("Conv", "Concat", "MP", "SP", "SPPCSPC", "RepConv", "ImplicitA", "ImplicitM"),
             "models.yolo": ("Model", "Detect", "IDetect")}


def _fuseforward(self, x):  # the bound method a fused official Conv pickles as getattr(obj, 'fuseforward')
    return x


@contextlib.contextmanager
def official_classes():
    saved = {k: sys.modules.get(k) for k in ("models", *_OFFICIAL)}
    sys.modules["models"] = types.ModuleType("models")
    classes = {}
    for mod_name, names in _OFFICIAL.items():
        mod = types.ModuleType(mod_name)
        for n in names:
            cls = type(n, (nn.Module,), {"__module__": mod_name, "fuseforward": _fuseforward})
            setattr(mod, n, cls)
            classes[n] = cls
        sys.modules[mod_name] = mod
    try:
        yield classes
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _relabel(m: nn.Module, classes: dict) -> nn.Module:
    """Our module tree as official classes (same __dict__, children relabelled, None children dropped)."""
    name = {"YOLOv7": "Model"}.get(type(m).__name__, type(m).__name__)
    if type(m).__module__.startswith("torch."):
        new = copy.copy(m)
    else:
        cls = classes[name]
        new = cls.__new__(cls)
        new.__dict__.update({k: v for k, v in m.__dict__.items() if k not in ("_sources", "_keep", "fused")})
    new.__dict__["_modules"] = OrderedDict((k, _relabel(v, classes)) for k, v in m._modules.items() if v is not None)
    if name == "Conv" and getattr(m, "bn", "x") is None:
        new.__dict__["forward"] = new.fuseforward  # what official fuse() leaves behind
    if name in ("Detect", "IDetect"):
        new.__dict__["stride"] = torch.tensor([8.0, 16.0, 32.0])
        new.__dict__["grid"] = [torch.zeros(1)] * 3
    return new


def official_model(model, classes, names=None):
    """A pickled-official-Model stand-in (fp16, as train.py and the released files store it)."""
    src = copy.deepcopy(model)
    off = _relabel(src, classes)
    for k in ("variant", "form", "names", "nc"):
        off.__dict__.pop(k, None)
    off.__dict__.update({
        "yaml": {"nc": model.nc, "depth_multiple": 1.0, "width_multiple": 1.0,
                 "backbone": [[-1, 1, "Conv", [32, 3, 2, None, 1, "nn.LeakyReLU(0.1)"]]], "head": []},
        "yaml_file": "yolov7.yaml", "save": [14, 21], "stride": torch.tensor([8.0, 16.0, 32.0]), "traced": False,
        "names": list(names or model.names), "nc": model.nc, "hyp": {"lr0": 0.01}, "gr": 1.0,
        "class_weights": torch.ones(model.nc),
    })
    return off.half()


def write_train_py(path, model, ema, classes, names=None):
    obj = {"epoch": 3, "best_fitness": np.array([0.42]), "training_results": "0/299 ...",
           "model": official_model(model, classes, names), "ema": official_model(ema, classes, names),
           "updates": 123, "optimizer": {"state": {}, "param_groups": [{"lr": 0.01, "params": [0, 1]}]},
           "wandb_id": None}
    torch.save(obj, path)


def write_released(path, model, classes, names=None):
    torch.save({"model": official_model(model, classes, names), "optimizer": None, "training_results": None,
                "epoch": -1}, path)


def perturbed(model, seed):
    m = copy.deepcopy(model)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(1 + 0.05 * torch.randn(p.shape, generator=g))
    return m


def globals_in(path) -> set[str]:
    import pickletools

    with zipfile.ZipFile(path) as z:
        data = z.read([n for n in z.namelist() if n.endswith("data.pkl")][0])
    return {arg.replace(" ", ".") for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"}


# --- Fixtures ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_training():
    return build_yolov7("yolov7-tiny", 8, "training", seed=0)


@pytest.fixture(scope="module")
def full_training():
    return build_yolov7("yolov7", 8, "training", seed=0)


@pytest.fixture(scope="module")
def images320():
    return calibration_images(320, seed=3)[[0, 3]].contiguous()


# --- Architecture -----------------------------------------------------------------------------------
@pytest.mark.parametrize("variant,form", list(MANIFESTS))
def test_state_dict_matches_official_manifest(variant, form):
    manifest = json.loads(MANIFESTS[variant, form].read_text())
    model = build_yolov7(variant, 8, form, seed=None)
    sd = model.state_dict()
    assert list(sd) == list(manifest)
    assert {k: list(v.shape) for k, v in sd.items()} == {k: v["shape"] for k, v in manifest.items()}
    assert describe_state_dict(sd) == (variant, form, False, 8)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    assert bns and all(bn.eps == 1e-3 for bn in bns)


def test_coco_head_shapes():
    sd = build_yolov7("yolov7-tiny", 80, "training", seed=None).state_dict()
    assert sd["model.77.m.2.weight"].shape == (255, 512, 1, 1)
    assert sd["model.77.im.0.implicit"].shape == (1, 255, 1, 1)
    assert sd["model.77.ia.2.implicit"].shape == (1, 512, 1, 1)
    assert describe_state_dict(sd) == ("yolov7-tiny", "training", False, 80)


def test_decode_known_answer():
    """Zero logits -> sigmoid 0.5: centre = (cell + 0.5) * stride, size = anchor."""
    anchors = torch.tensor([[[10, 13], [16, 30], [33, 23]]], dtype=torch.float32)
    raw = torch.zeros(1, 3, 4, 5, 13)
    out = decode_level(raw, anchors.view(1, 3, 1, 1, 2), 8)
    assert out.shape == (1, 3 * 4 * 5, 13)
    row = 1 * 20 + 2 * 5 + 3  # anchor 1, y 2, x 3
    assert out[0, row, :4].tolist() == [28.0, 20.0, 16.0, 30.0]
    assert torch.all(out[0, :, 4:] == 0.5)


def test_untrained_is_deterministic_and_image_dependent(tiny_training, images320):
    again = build_yolov7("yolov7-tiny", 8, "training", seed=0)
    assert all(torch.equal(a, b) for a, b in zip(tiny_training.state_dict().values(), again.state_dict().values()))
    with torch.no_grad():
        y = tiny_training(images320)
    logits = torch.logit(y[..., 4].clamp(1e-6, 1 - 1e-6))
    assert (logits[0] - logits[1]).abs().mean() > 0.3  # two different images give different objectness


@pytest.mark.parametrize("variant", ["yolov7-tiny", "yolov7"])
def test_fuse_and_deploy_forms_agree(variant, tiny_training, full_training, images320):
    """training unfused = training fused = deploy (implicits folded) unfused = deploy fused."""
    model = tiny_training if variant == "yolov7-tiny" else full_training
    deploy = to_deploy(model)
    assert deploy.form == "deploy" and len(deploy.state_dict()) == (338 if variant == "yolov7-tiny" else 560)
    with torch.no_grad():
        ref = model(images320)
        outs = {"training fused": copy.deepcopy(model).fuse()(images320), "deploy": deploy(images320),
                "deploy fused": copy.deepcopy(deploy).fuse()(images320)}
    assert ref.shape == (2, 3 * (40 * 40 + 20 * 20 + 10 * 10), 13)
    for name, y in outs.items():
        box, score = split_diff(ref, y)
        assert box < BOX_TOL and score < SCORE_TOL, (name, box, score)
    fused_keys = len(copy.deepcopy(model).fuse().state_dict())
    assert fused_keys == (124 if variant == "yolov7-tiny" else 192)


# --- Official-format files -------------------------------------------------------------------------
def test_train_py_checkpoint_loads_ema_fp16(tmp_path, tiny_training):
    ema = perturbed(tiny_training, 1)
    names = ["b", "e", "l", "s", "m", "c", "ch", "cap"]
    path = tmp_path / "best.pt"
    with official_classes() as classes:
        write_train_py(path, tiny_training, ema, classes, names)
    found = globals_in(path)
    assert {"models.yolo.Model", "models.yolo.IDetect", "models.common.ImplicitA", "models.common.SP",
            "torch.HalfStorage", "__builtin__.set", "_codecs.encode", "numpy.dtype"} <= found
    assert any(g.endswith("multiarray._reconstruct") for g in found)
    with pytest.raises(Exception):  # what the official loader meets on torch >= 2.6
        torch.load(path, weights_only=True)
    ckpt = read_detector_checkpoint(path)
    assert (ckpt.variant, ckpt.form, ckpt.fused, ckpt.nc, ckpt.names) == ("yolov7-tiny", "training", False, 8, names)
    assert ckpt.dtype == torch.float16 and "ema" in ckpt.origin
    expected = {k: (v.half() if v.is_floating_point() else v) for k, v in ema.state_dict().items()}
    assert list(ckpt.state_dict) == list(expected)
    assert all(torch.equal(ckpt.state_dict[k], v) for k, v in expected.items())
    model = model_from_checkpoint(ckpt)
    assert model.names == names and next(model.parameters()).dtype == torch.float32


@pytest.mark.parametrize("fuse", [False, True])
def test_released_and_fused_files_load(tmp_path, tiny_training, images320, fuse):
    deploy = to_deploy(tiny_training)
    src = copy.deepcopy(deploy).fuse() if fuse else deploy
    path = tmp_path / "yolov7-tiny.pt"
    with official_classes() as classes:
        write_released(path, src, classes)
    found = globals_in(path)
    assert ("__builtin__.getattr" in found) == fuse and ("torch.nn.modules.batchnorm.BatchNorm2d" in found) != fuse
    ckpt = read_detector_checkpoint(path)
    assert (ckpt.variant, ckpt.form, ckpt.fused, len(ckpt.state_dict)) == ("yolov7-tiny", "deploy", fuse, 118 if fuse else 338)
    assert ckpt.origin == "pickled models.yolo.Model (model)"  # no ema in a released / stripped file
    loaded = model_from_checkpoint(ckpt)
    same = copy.deepcopy(src).half().float()  # the weights as stored, in fp32
    with torch.no_grad():
        assert torch.equal(loaded(images320), same(images320))


def test_plain_state_dict_and_safetensors_load(tmp_path, tiny_training):
    from safetensors.torch import save_file

    sd = tiny_training.state_dict()
    torch.save(sd, tmp_path / "sd.pth")
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "sd.safetensors"))
    for name in ("sd.pth", "sd.safetensors"):
        ckpt = read_detector_checkpoint(tmp_path / name)
        assert (ckpt.variant, ckpt.form, ckpt.nc, ckpt.names) == ("yolov7-tiny", "training", 8, None)
        assert all(torch.equal(ckpt.state_dict[k], v) for k, v in sd.items())


def test_wrong_state_dict_is_explained(tmp_path):
    torch.save({"backbone.weight": torch.zeros(3)}, tmp_path / "x.pth")
    with pytest.raises(CheckpointError, match="not a YOLOv7"):
        read_detector_checkpoint(tmp_path / "x.pth")


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_malicious_pickles_are_refused(tmp_path):
    marker = tmp_path / "pwned"
    zipped = tmp_path / "evil.pt"
    torch.save({"model": _Evil(marker), "epoch": -1}, zipped)
    with pytest.raises(CheckpointError, match=r"refused.*(posix|os)\.system"):
        read_detector_checkpoint(zipped)
    legacy = tmp_path / "evil_legacy.pt"
    legacy.write_bytes(pickle.dumps(_Evil(marker), protocol=2))
    with pytest.raises(CheckpointError):
        read_detector_checkpoint(legacy)
    assert not marker.exists()


def test_other_official_cfgs_are_refused(tmp_path, tiny_training):
    path = tmp_path / "x.pt"
    with official_classes() as classes:
        off = official_model(tiny_training, classes)
        reorg = type("ReOrg", (nn.Module,), {"__module__": "models.common"})
        sys.modules["models.common"].ReOrg = reorg
        off.model._modules["0"] = reorg()
        torch.save({"model": off}, path)
    with pytest.raises(CheckpointError, match="models.common.ReOrg"):
        read_detector_checkpoint(path)


# --- Pre/post-processing (worked answers) -------------------------------------------------------------
def test_letterbox_worked_answers():
    frame = np.full((720, 1280, 3), 7, np.uint8)
    img, lb = R.letterbox(frame)
    assert img.shape == (640, 640, 3) and lb.gain == 0.5 and lb.pad == (0, 140)
    assert (img[:140] == LETTERBOX_PAD_VALUE).all() and (img[500:] == LETTERBOX_PAD_VALUE).all()
    assert (img[140:500] == 7).all()
    img, lb = R.letterbox(frame, auto=True)
    assert img.shape == (384, 640, 3) and lb.pad == (0, 12)
    small = np.zeros((200, 300, 3), np.uint8)
    img, lb = R.letterbox(small)  # r = 32/15, 640 x 427, pad 213 -> 106 top, 107 bottom
    assert img.shape == (640, 640, 3) and lb.pad == (0, 106) and abs(lb.gain - 640 / 300) < 1e-12
    assert (img[:106] == 114).all() and (img[106:533] == 0).all() and (img[533:] == 114).all()
    img, lb = R.letterbox(small, auto=True)
    assert img.shape == (448, 640, 3) and lb.pad == (0, 10)
    x = R.to_input(img)
    assert x.shape == (1, 3, 448, 640) and x.dtype == np.float32 and abs(float(x.max()) - 114 / 255) < 1e-7


def test_scale_boxes_worked_answers():
    out = R.scale_boxes(np.array([[100.0, 140.0, 300.0, 500.0], [-5, 100, 700, 600]]), (640, 640), (1280, 720))
    np.testing.assert_allclose(out, [[200, 0, 600, 720], [0, 0, 1280, 720]])
    # 300x200 in 640x448: gain 32/15, official recomputed pad (448 - 426.67) / 2 = 10.667
    out = R.scale_boxes(np.array([[64.0, 10.0 + 2 / 3, 640.0, 448.0]]), (640, 448), (300, 200))
    np.testing.assert_allclose(out, [[30, 0, 300, 200]], atol=1e-4)


def _preds(rows, nc=3):
    """rows of (cx, cy, w, h, obj, class, cls_score) -> (1, n, 5+nc)."""
    p = np.zeros((1, len(rows), 5 + nc), np.float32)
    for i, (cx, cy, w, h, obj, c, s) in enumerate(rows):
        p[0, i, :5] = cx, cy, w, h, obj
        p[0, i, 5 + c] = s
    return p


def test_nms_worked_answer():
    # A (0..10) 0.9; B (1..11) 0.8, IoU 81/119 = 0.68 > 0.45 -> suppressed; C = B but class 1 -> kept;
    # D far away 0.7; E score 0.5 x 0.4 = 0.2 <= 0.25 -> dropped; F objectness 0.2 -> dropped.
    p = _preds([(5, 5, 10, 10, 0.9, 0, 1.0), (6, 6, 10, 10, 1.0, 0, 0.8), (6, 6, 10, 10, 1.0, 1, 0.85),
                (25, 25, 10, 10, 0.7, 2, 1.0), (50, 50, 4, 4, 0.5, 0, 0.4), (80, 80, 4, 4, 0.2, 0, 1.0)])
    (det,) = R.non_max_suppression(p)
    np.testing.assert_allclose(det, [[0, 0, 10, 10, 0.9, 0], [1, 1, 11, 11, 0.85, 1], [20, 20, 30, 30, 0.7, 2]],
                               rtol=1e-6)
    (loose,) = R.non_max_suppression(p, iou_threshold=0.7)  # 0.68 <= 0.7: B survives
    assert len(loose) == 4 and loose[2, 4] == np.float32(0.8)
    (capped,) = R.non_max_suppression(p, max_det=2)
    assert len(capped) == 2
    (one,) = R.non_max_suppression(_preds([(5, 5, 2, 2, 0.3, 0, 0.1)], nc=1))  # nc = 1: score = objectness
    assert one[0, 4] == np.float32(0.3)


def test_manipulated_object_rules():
    # frame-pixel detections, best first: A class 0 0.9, B class 1 0.4, C class 0 0.3
    det = np.array([[10, 10, 20, 20, 0.9, 0], [30, 30, 60, 60, 0.4, 1], [0, 0, 5, 5, 0.3, 0]], np.float32)
    live = R.choose_manipulated_object(det)
    assert live.object_id == 1 and live.box == (10, 10, 20, 20) and live.name == H2O_OBJECTS[1]
    authors = R.authors_choice(det)  # ascending C, B, A: first per class C (0), B (1); the last wins: B
    assert authors.object_id == 2 and authors.box == (30, 30, 60, 60)
    assert R.choose_manipulated_object(det[:0]) == R.NO_OBJECT == R.authors_choice(det[:0])


def test_detect_postprocess_maps_to_frame():
    frame = np.zeros((720, 1280, 3), np.uint8)
    x, boxes = R.preprocess([frame])
    assert x.shape == (1, 3, DETECTOR_INPUT_SIZE, DETECTOR_INPUT_SIZE)
    p = _preds([(320, 320, 100, 50, 0.9, 2, 0.9)])
    (det,) = R.detect_postprocess(p, boxes)
    np.testing.assert_allclose(det[0, :4], [540, 310, 740, 410])  # (270..370, 295..345) -> minus pad, x2


# --- Export -------------------------------------------------------------------------------------------
def _args(weights=None, variant="yolov7-tiny", nms=False):
    return argparse.Namespace(detector_weights=weights, detector_variant=variant, detector_nms=nms)


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory, tiny_training):
    """Export from a train.py-format fp16 file (the ema differs from the model) with NMS, once."""
    tmp = tmp_path_factory.mktemp("tiny_export")
    ema = perturbed(tiny_training, 2)
    with official_classes() as classes:
        write_train_py(tmp / "best.pt", tiny_training, ema, classes)
    stages = D.build(_args(tmp / "best.pt", nms=True))
    results = [export_stage(s, tmp, log=lambda *_: None) for s in stages]
    reference = copy.deepcopy(ema).half().float().eval()
    return tmp, results, reference


def test_tiny_export_equals_reference(tiny_export):
    tmp, results, reference = tiny_export
    assert [r.path.name for r in results] == ["detector.onnx", "detector_nms.onnx"]
    model = onnx.load(str(tmp / "detector.onnx"))
    assert [i.name for i in model.graph.input] == ["images"] and [o.name for o in model.graph.output] == ["predictions"]
    meta = {p.key: p.value for p in model.metadata_props}
    facts = json.loads(meta[C.META_FACTS])
    assert facts["class_names"] == list(H2O_OBJECTS[1:]) and facts["nc"] == 8 and facts["variant"] == "yolov7-tiny"
    assert facts["form"] == "training" and facts["weights_dtype"] == "float16" and "ema" in facts["weights_entry"]
    assert facts["conf_threshold"] == 0.25 and facts["letterbox_pad_value"] == 114
    assert meta[C.META_UNTRAINED] == "false" and meta[C.META_WEIGHTS] == results[0].weights != "untrained"
    x = calibration_images(640, seed=9)[[0, 1, 3]].contiguous()  # batch 3: a batch size not traced
    got = run_onnx(tmp / "detector.onnx", {"images": x.numpy()})["predictions"]
    with torch.no_grad():
        ref = reference(x).numpy()
    assert got.shape == (3, 25200, 13)
    box, score = split_diff(got, ref)
    assert box < BOX_TOL and score < SCORE_TOL, (box, score)


def test_graph_nms_equals_reference_nms(tiny_export):
    """detector_nms.onnx selects exactly what the reference NMS (official YOLOv7 rule) selects on the
    graph's own predictions, and so does the runtime's compiled NMS: same rows, same order."""
    tmp, _, _ = tiny_export
    x = calibration_images(640, seed=9)[[0, 3]].contiguous().numpy()
    counts = []
    for conf, iou in ((0.25, 0.45), (0.1, 0.6), (0.4, 0.3)):
        c32, i32 = np.float32(conf), np.float32(iou)
        out = run_onnx(tmp / "detector_nms.onnx", {"images": x, "conf_threshold": np.array([c32]),
                                                    "iou_threshold": np.array([i32])})
        want = D.numpy_detections(out["predictions"], float(c32), float(i32))
        np.testing.assert_array_equal(out["detections"], want)
        runtime = R.non_max_suppression(out["predictions"], float(c32), float(i32))
        np.testing.assert_array_equal(np.concatenate([np.c_[np.full(len(d), b), d] for b, d in enumerate(runtime)]),
                                      want)
        counts.append(len(want))
    assert counts[1] > counts[0] > 0 and counts[2] < counts[0]  # the thresholds really are inputs


def test_runtime_takes_the_graph_detections_as_they_are(tiny_export, monkeypatch):
    from export.writer import write_manifest
    from runtime.core.nms import float32_threshold
    from runtime.models import DetectorModel
    from runtime.session import open_stage, read_manifest

    tmp, results, _ = tiny_export
    write_manifest(tmp, results)
    stage = open_stage(tmp, "detector", read_manifest(tmp), "cpu", 1, file_name="detector_nms.onnx")
    model = DetectorModel(stage)
    assert model.graph_nms
    frame = (calibration_images(640, seed=9)[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    image, box = R.letterbox(frame)
    thresholds = {"conf_threshold": np.array([stage.facts["conf_threshold"]], np.float32),
                  "iou_threshold": np.array([float32_threshold(stage.facts["iou_threshold"])], np.float32)}
    out = stage.session.run(None, {"images": R.to_input(image), **thresholds})
    want = R.choose_manipulated_object(R.graph_detections(out[1], [box])[0])
    assert want.object_id > 0

    def redone(*args, **kwargs):
        raise AssertionError("NMS redone on the graph's predictions")

    monkeypatch.setattr(R, "non_max_suppression", redone)
    got = model(frame)
    assert got.object_id == want.object_id and tuple(got.box_xyxy) == want.box and got.score == want.score


@pytest.mark.slow
def test_full_yolov7_released_file_exports(tmp_path, full_training):
    deploy = to_deploy(full_training)
    with official_classes() as classes:
        write_released(tmp_path / "yolov7.pt", deploy, classes)
    (stage,) = D.build(_args(tmp_path / "yolov7.pt", variant="yolov7-tiny"))  # variant comes from the file
    assert stage.extra_facts["variant"] == "yolov7" and stage.extra_facts["form"] == "deploy"
    result = export_stage(stage, tmp_path, log=lambda *_: None)
    x = calibration_images(640, seed=9)[[3]].contiguous()
    got = run_onnx(result.path, {"images": x.numpy()})["predictions"]
    with torch.no_grad():
        ref = copy.deepcopy(deploy).half().float()(x).numpy()
    box, score = split_diff(got, ref)
    assert box < BOX_TOL and score < SCORE_TOL, (box, score)


def test_cli_reports_refused_file(tmp_path, capsys):
    from export.cli import main

    torch.save({"model": _Evil(tmp_path / "m")}, tmp_path / "evil.pt")
    rc = main(["--stages", "detector", "--detector-weights", str(tmp_path / "evil.pt"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "refused" in err and "Traceback" not in err
    assert not (tmp_path / "m").exists() and not (tmp_path / "o" / "detector.onnx").exists()
