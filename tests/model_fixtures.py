"""Small stand-ins for the stage networks, exported through the real exporter once per test process.

The full DPT-Hybrid runs ~7 s a frame on two shared cores and EffHandEgoNet3D ~1.6 s, far too slow to
stream a clip in a test. These seeded nets keep each stage's real graph wrapper (DepthStage's
normalisation, PoseStage's in-graph masking, soft-argmax and lifting, the real action transformer) and
its exact contract, metadata and manifest, and run in milliseconds. The parity test also runs the real
pose architecture on a few frames.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from export.stage import ExportStage
from export.writer import export_stage, write_manifest
from runtime.core.contract import ACTION, DEPTH, DETECTOR, FRAME, POSE
from runtime.core.facts import DEPTH_INPUT_SIZE, H2O_OBJECTS, HEATMAP_SIZE, NUM_JOINTS
from sharp_ref.action_transformer import build_action_transformer
from sharp_ref.dpt_hybrid import DepthStage
from sharp_ref.stages import ActionStage, FrameStage, PoseStage
from sharp_ref.yolov7_head import decode_level

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_VIDEO = ROOT / "samples" / "sample.mp4"
SAMPLE_CAM = ROOT / "samples" / "cam.json"
SEED = 1234


class TinyDepthNet(nn.Module):
    """(B,3,384,384) normalised -> (B,384,384) >= 0 with real spatial structure (a seeded 2-conv net)."""

    def __init__(self) -> None:
        super().__init__()
        self.down = nn.Conv2d(3, 8, 8, stride=8)
        self.mix = nn.Conv2d(8, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.mix(torch.tanh(self.down(x)))
        y = y - y.mean(dim=(-2, -1), keepdim=True)  # centred: the mask keeps part of a frame, not all of it
        y = F.interpolate(y, size=(DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE), mode="bilinear", align_corners=False)
        return F.softplus(8.0 * y).squeeze(1)


class TinyPoseNet(nn.Module):
    """EffHandEgoNet3D's interface: normalised (B,3,512,512) -> heatmaps (B,42,128,128), left, right, z (mm)."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Conv2d(3, 12, 4, stride=4)
        self.heat = nn.Conv2d(12, NUM_JOINTS, 3, padding=1)
        self.left = nn.Linear(12 * 16, 2)
        self.right = nn.Linear(12 * 16, 2)
        self.z = nn.Linear(12 * 16, NUM_JOINTS)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        f = torch.tanh(self.stem(x))
        heatmaps = torch.sigmoid(3.0 * self.heat(f) - 1.0)  # content-dependent, never all ~0
        assert heatmaps.shape[-1] == HEATMAP_SIZE
        pooled = F.avg_pool2d(f, 32).flatten(1)  # 128x128 -> 4x4
        z = 450.0 + 150.0 * torch.tanh(self.z(pooled))
        return heatmaps, 6.0 * self.left(pooled), 6.0 * self.right(pooled), z


class TinyDetector(nn.Module):
    """YOLOv7's output contract: (B,3,640,640) -> decoded pre-NMS (B, 3*20*20, 5+8) via the real decode_level."""

    def __init__(self, nc: int = len(H2O_OBJECTS) - 1) -> None:
        super().__init__()
        self.no = 5 + nc
        self.stem = nn.Conv2d(3, 16, 32, stride=32)  # 640 -> 20x20 cells
        self.head = nn.Conv2d(16, 3 * self.no, 1)
        self.register_buffer("anchor_grid", torch.tensor([[90.0, 90.0], [180.0, 140.0], [300.0, 300.0]]))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.head(torch.tanh(self.stem(images)))
        b, _, ny, nx = x.shape
        raw = x.view(b, 3, self.no, ny, nx).permute(0, 1, 3, 4, 2)
        return decode_level(raw, self.anchor_grid, 32)


def tiny_detector() -> TinyDetector:
    det = seeded(TinyDetector(), SEED + 2)
    with torch.no_grad():
        det.head.bias.view(3, det.no)[:, 4] -= 1.5  # objectness: a few boxes pass 0.25, not hundreds
        det.head.weight.mul_(4.0)  # and which ones depends on the image
    return det.eval()


def seeded(module: nn.Module, seed: int) -> nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * (0.5 / max(1, p[0].numel()) ** 0.5))
    return module.eval()


@dataclass
class TinyModels:
    """The exported folder and the very torch modules it was exported from (the parity oracle's weights)."""

    models_dir: Path
    depth: nn.Module
    pose: nn.Module
    action: nn.Module
    detector: nn.Module


def _sample(batch: int, c: int, size: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, c, size, size, generator=g)


def tiny_stages() -> tuple[list[ExportStage], TinyModels]:
    from export.frame import frame_inputs
    from export.samples import action_inputs, pose_inputs

    depth = DepthStage(seeded(TinyDepthNet(), SEED)).eval()
    pose = PoseStage(seeded(TinyPoseNet(), SEED + 1)).eval()
    action_net, tag = build_action_transformer(None)
    action = ActionStage(action_net).eval()
    detector = tiny_detector()
    common = dict(weights="untrained", source="tiny test stand-in, seeded")
    frame_check = frame_inputs(batch=2, seed=1)
    stages = [
        ExportStage(contract=DEPTH, module=depth, example_inputs=(_sample(1, 3, 384, 0),),
                    check_inputs=(_sample(2, 3, 384, 1),), **common),
        ExportStage(contract=POSE, module=pose, example_inputs=pose_inputs(batch=1),
                    check_inputs=pose_inputs(batch=2, depth_hw=(360, 640), seed=1), **common),
        ExportStage(contract=ACTION, module=action, example_inputs=action_inputs(batch=1),
                    check_inputs=action_inputs(batch=2, seed=1), weights=tag,
                    source="deterministic initialisation"),
        ExportStage(contract=FRAME, module=FrameStage(depth, pose).eval(), example_inputs=frame_inputs(batch=1),
                    check_inputs=frame_check, **common),
        ExportStage(contract=DETECTOR, module=detector, example_inputs=(_sample(1, 3, 640, 2),),
                    check_inputs=(_sample(2, 3, 640, 3),),
                    extra_facts={"class_names": list(H2O_OBJECTS[1:]), "nc": len(H2O_OBJECTS) - 1,
                                 "class_names_match_h2o": True}, **common),
    ]
    return stages, TinyModels(Path(), depth, pose, action, detector)


def export_into(out_dir: Path, stages: list[ExportStage]) -> Path:
    results = [export_stage(s, out_dir, log=lambda *a, **k: None) for s in stages]
    write_manifest(out_dir, results)
    return out_dir


@functools.lru_cache(maxsize=None)
def tiny_models() -> TinyModels:
    """Export the tiny depth, pose and action stages once per process into a temporary folder."""
    out = Path(tempfile.mkdtemp(prefix="sharp-tiny-models-"))
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    stages, models = tiny_stages()
    export_into(out, stages)
    models.models_dir = out
    return models


def copy_models(src: Path, dst: Path, stages: tuple[str, ...] | None = None) -> Path:
    """A copy of a models folder (optionally only some stages) whose manifest lists exactly what is there."""
    import json

    dst.mkdir(parents=True, exist_ok=True)
    doc = json.loads((src / "manifest.json").read_text())
    keep = [e for e in doc["files"] if stages is None or e["stage"] in stages]
    for e in keep:
        shutil.copyfile(src / e["file"], dst / e["file"])
        if "verify" in e:
            shutil.copyfile(src / e["verify"]["canary"], dst / e["verify"]["canary"])
    doc["files"] = keep
    (dst / "manifest.json").write_text(json.dumps(doc, indent=2))
    return dst
