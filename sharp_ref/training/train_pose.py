"""Train EffHandEgoNet3D the SHARP way: SGD lr 0.1 momentum 0.9, halved at epochs 50, 60, ... 100, batch 32.

The best epoch by validation MPJPE (mm, both hands, annotated hands; the authors keep the lowest) is
saved as `checkpoint_best.pth` in their format, so `sharp-export --pose-weights` takes it unchanged;
`last.pth` holds the resume state. `input_size` other than 512 gives a reduced network (same layers, Linear
heads sized to the smaller trunk map) for quick experiments and tests; its checkpoint does not fit the
512 model and is not exportable as the pose stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader

from runtime.core.facts import POSE_INPUT_SIZE
from runtime.core.metrics import HandErrorAccumulator
from sharp_ref import h2o
from sharp_ref.effhandegonet3d import EffHandEgoNet3D, build_effhandegonet3d
from sharp_ref.efficientnet_v2 import HEAD_CH
from sharp_ref.geometry import lift, soft_argmax, to_pixels
from sharp_ref.training import (
    TrainingError,
    progress,
    start_run,
)
from sharp_ref.training.augment import PoseAugmentation
from sharp_ref.training.datasets import TRAIN_THRESHOLDS, PoseFrames
from sharp_ref.training.loop import BatchResult, BestBy, run_epochs
from sharp_ref.training.losses import SharpPoseLoss

TRUNK_STRIDE = 32
AUTHORS_MILESTONES = (50, 60, 70, 80, 90, 100)
AUTHORS_SEED = 37  # cfgs/config_h2o_3D.yaml


def pooled_features(input_size: int) -> int:
    """in_features of the Linear heads: 1280 channels x (trunk map / 2)^2; 81920 at 512."""
    if input_size % (2 * TRUNK_STRIDE):
        raise TrainingError(f"input size {input_size} must be a multiple of {2 * TRUNK_STRIDE}")
    return HEAD_CH * (input_size // (2 * TRUNK_STRIDE)) ** 2


def resize_heads(model: EffHandEgoNet3D, input_size: int) -> EffHandEgoNet3D:
    """Give the four Linear heads the in_features a smaller input needs (biases kept, weights re-drawn)."""
    n = pooled_features(input_size)
    if n == model.left_hand.in_features:
        return model
    g = torch.Generator().manual_seed(AUTHORS_SEED)
    for name in ("left_hand", "right_hand", "z_estimation_l", "z_estimation_r"):
        old: nn.Linear = getattr(model, name)
        new = nn.Linear(n, old.out_features)
        with torch.no_grad():
            new.weight.copy_((torch.rand(new.weight.shape, generator=g) * 2 - 1) / math.sqrt(n))
            new.bias.copy_(old.bias)
        setattr(model, name, new)
    return model


class TinyTrunk(nn.Module):
    """A 5-conv stand-in for EfficientNetV2-S with the same output (1280 channels, stride 32), for CPU tests.

    The full trunk costs seconds a step on a small CPU; the learning tests exercise the data, loss,
    optimiser, decoding and metrics with this instead. Not SHARP's network; never exported.
    """

    def __init__(self) -> None:
        super().__init__()
        chans = (3, 24, 48, 96, 192)
        layers: list[nn.Module] = []
        for cin, cout in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(cin, cout, 3, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.SiLU()]
        layers += [nn.Conv2d(chans[-1], HEAD_CH, 3, 2, 1, bias=False), nn.BatchNorm2d(HEAD_CH), nn.SiLU()]
        self.backbone = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(x)


TRUNKS = ("efficientnet_v2_s", "tiny")
TINY_HEATMAP_PRIOR_LOGIT = -4.0


def build_pose_model(input_size: int = POSE_INPUT_SIZE, init_weights: Path | None = None,
                     backbone_weights: Path | None = None, trunk: str = "efficientnet_v2_s") -> EffHandEgoNet3D:
    """The network to train: the deterministic init, the authors' checkpoint, or an ImageNet trunk.

    trunk "tiny" (tests only) swaps in TinyTrunk on a seeded plain init with z biased to 450 mm and the
    heatmap logits to -4 (with the authors' IoU loss, maps starting at 0.5 everywhere learn very slowly).
    """
    if trunk == "tiny":
        torch.manual_seed(AUTHORS_SEED)
        model = EffHandEgoNet3D()
        model.backbone = TinyTrunk()
        model = resize_heads(model, input_size)
        with torch.no_grad():
            for head in (model.z_estimation_l, model.z_estimation_r):
                head.bias.fill_(450.0)
            for up in (model.left_pose, model.right_pose):  # sigmoid prior 0.018: IoU gradients start non-vanishing
                up.final.bias.fill_(TINY_HEATMAP_PRIOR_LOGIT)
        return model
    if trunk not in TRUNKS:
        raise TrainingError(f"unknown trunk {trunk!r}; choose from {', '.join(TRUNKS)}")
    model, _ = build_effhandegonet3d(init_weights, backbone_weights)
    return resize_heads(model, input_size)


@dataclass
class PoseTrainConfig:
    data: Path
    out: Path
    splits: Path | None = None  # folder with pose_train.txt / pose_val.txt; default: the dataset folder
    input_size: int = POSE_INPUT_SIZE
    epochs: int = 110
    batch_size: int = 32
    lr: float = 0.1
    optimizer: str = "sgd"  # the recipe; "adamw" for quick fits (the IoU loss's gradients are tiny for SGD early on)
    momentum: float = 0.9
    weight_decay: float = 0.0
    milestones: tuple[int, ...] = AUTHORS_MILESTONES
    gamma: float = 0.5
    seed: int = AUTHORS_SEED
    workers: int = 0
    device: str = "auto"
    amp: bool = False  # fp16 autocast + grad scaler on CUDA, as the authors train
    mask: bool = True
    hand_selection: str = "predicted"
    augment: bool = True
    blur_p: float = 0.0
    init_weights: Path | None = None
    backbone_weights: Path | None = None
    freeze_backbone: bool = False
    trunk: str = "efficientnet_v2_s"
    cache_images: bool = False
    max_train: int | None = None
    max_val: int | None = None
    resume: bool = True
    early_stopping: int | None = None  # epochs without a better val MPJPE before stopping
    show_progress: bool = True
    threads: int | None = None


def pose_split(cfg: PoseTrainConfig, split: str, limit: int | None) -> list[h2o.PoseFrame]:
    frames = h2o.read_pose_split(h2o.split_file(cfg.splits or cfg.data, "pose", split))
    if not frames:
        raise TrainingError(f"the {split} pose split is empty")
    return frames[:limit] if limit else frames


def forward_eval(model: nn.Module, batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
    """Network outputs plus the authors' decoding: uv = soft-argmax * (W, H), xyz = z K^-1 [u v 1]."""
    heatmaps, left, right, z = model(batch["image"].to(device))
    uv = to_pixels(soft_argmax(heatmaps), batch["image_size"].to(device))
    xyz = lift(uv, z, batch["K"].to(device))
    return {"heatmaps": heatmaps, "left": left, "right": right, "z": z, "uv": uv, "xyz": xyz}


@torch.no_grad()
def validate(model: nn.Module, loader: DataLoader, device: torch.device, loss_fn: SharpPoseLoss,
             show_progress: bool = False) -> dict[str, float]:
    """Val loss, handedness accuracy, MPJPE on annotated hands (selection) and the paper's (also predicted)."""
    model.eval()
    gt_only, paper = HandErrorAccumulator(), HandErrorAccumulator()
    losses, correct, count = [], 0, 0
    bar = progress(len(loader.dataset), show_progress)
    for batch in loader:
        out = forward_eval(model, batch, device)
        present = batch["present"].to(device)
        parts = loss_fn(out["heatmaps"], out["left"], out["right"], out["z"],
                        batch["heatmaps"].to(device), present, batch["z"].to(device))
        n = present.shape[0]
        losses.append(float(parts.total) * n)
        pred_present = torch.stack([out["left"].argmax(1), out["right"].argmax(1)], 1)
        correct += int((pred_present == present).sum())
        count += 2 * n
        xyz, gt = out["xyz"].cpu().numpy(), batch["xyz"].numpy()
        gt_present = batch["present"].numpy().astype(bool)
        gt_only.update(xyz, gt, gt_present)
        paper.update(xyz, gt, gt_present, pred_present.cpu().numpy().astype(bool))
        bar.update(count // 2)
    bar.close()
    a, b = gt_only.result(), paper.result()
    return {
        "val_loss": sum(losses) / max(1, count // 2),
        "val_handedness_acc": correct / max(1, count),
        "val_mpjpe": a["both"], "val_mpjpe_left": a["left"], "val_mpjpe_right": a["right"],
        "val_mpjpe_paper": b["both"], "val_mpjpe_paper_left": b["left"], "val_mpjpe_paper_right": b["right"],
    }


def freeze(model: EffHandEgoNet3D) -> None:
    for p in model.backbone.parameters():
        p.requires_grad_(False)


def train_mode(model: EffHandEgoNet3D, frozen_backbone: bool) -> None:
    model.train()
    if frozen_backbone:
        model.backbone.eval()  # fixed BN statistics as well as fixed weights


def train_pose(cfg: PoseTrainConfig) -> dict:
    """Run (or resume) a pose training; returns the final summary (also the last metrics-log line)."""
    device, out = start_run(cfg.threads, cfg.seed, cfg.device, cfg.out)
    aug = PoseAugmentation(blur_p=cfg.blur_p)
    train_set = PoseFrames(cfg.data, pose_split(cfg, "train", cfg.max_train), train=cfg.augment, mask=cfg.mask,
                           input_size=cfg.input_size, augmentation=aug, seed=cfg.seed,
                           cache_images=cfg.cache_images)
    if not cfg.augment:  # still draw the training thresholds (unmasked and the default)
        train_set.thresholds = TRAIN_THRESHOLDS
    val_set = PoseFrames(cfg.data, pose_split(cfg, "val", cfg.max_val), train=False, mask=cfg.mask,
                         input_size=cfg.input_size, seed=cfg.seed, cache_images=cfg.cache_images)
    model = build_pose_model(cfg.input_size, cfg.init_weights, cfg.backbone_weights, cfg.trunk).to(device)
    if cfg.freeze_backbone:
        freeze(model)
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "sgd":
        optimizer = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    elif cfg.optimizer == "adamw":
        optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        raise TrainingError(f"unknown optimizer {cfg.optimizer!r}; choose sgd or adamw")
    use_amp = cfg.amp and device.type == "cuda"
    loss_fn = SharpPoseLoss(cfg.hand_selection)

    def step(batch: dict) -> BatchResult:
        with torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
            heatmaps, left, right, z = model(batch["image"].to(device))
        parts = loss_fn(heatmaps.float(), left.float(), right.float(), z.float(),
                        batch["heatmaps"].to(device), batch["present"].to(device), batch["z"].to(device))
        n = batch["image"].shape[0]
        return BatchResult(parts.total, n, {k: v * n for k, v in parts.as_floats().items()})

    def describe(record: dict) -> str:
        return (f"epoch {record['epoch'] + 1}/{cfg.epochs} loss {record['train_total']:.4f} "
                f"val MPJPE {record['val_mpjpe']:.1f} mm (best {record['best_val_mpjpe']:.1f})")

    return run_epochs(cfg, out, model, optimizer, train_set, val_set, step,
                      lambda loader: validate(model, loader, device, loss_fn), BestBy("val_mpjpe", lower_is_better=True),
                      train_mode=lambda: train_mode(model, cfg.freeze_backbone),
                      scaler=torch.amp.GradScaler("cuda", enabled=use_amp), describe=describe)
