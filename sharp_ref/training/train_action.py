"""Train the Hand3DActionTransformer the SHARP way: AdamW lr 1e-3 (weight decay 1e-4), cross-entropy,
batch 64, lr halved at epochs 500, 700, 900, 1100 (cfgs/ar_train.yaml, train_ar.py).

Training-time dropout as their config has it: 0.3 on attention (in the model), 0.1 after each encoder
layer and 0.2 before the head; the last two are added here with forward hooks and a Dropout rate, which
leaves the state dict (29 keys) unchanged. The best epoch by validation accuracy (ties: the later one,
as theirs) is saved as `checkpoint_best.pth`, loadable by `build_action_transformer` / `sharp-export`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from sharp_ref import h2o
from sharp_ref.action_transformer import Hand3DActionTransformer, build_action_transformer
from sharp_ref.training import TrainingError, progress, start_run
from sharp_ref.training.augment import ActionAugmentation
from sharp_ref.training.datasets import ActionClips
from sharp_ref.training.loop import BatchResult, BestBy, run_epochs

AUTHORS_MILESTONES = (500, 700, 900, 1100)
AUTHORS_SEED = 42  # cfgs/ar_train.yaml seed_num


@dataclass
class ActionTrainConfig:
    data: Path
    out: Path
    splits: Path | None = None  # folder with action_train.txt / action_val.txt; default: the dataset folder
    epochs: int = 1000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    milestones: tuple[int, ...] = AUTHORS_MILESTONES
    gamma: float = 0.5
    seed: int = AUTHORS_SEED
    encoder_dropout: float = 0.1
    head_dropout: float = 0.2
    pose_source: str = "gt"
    object_source: str = "gt"
    pose_root: Path | None = None
    pose_folder: str = h2o.PRED_POSE_DIR
    detector_folder: str = "obj_pose_ownmodel"
    augment: bool = True
    vanish_p: float = 0.2
    init_weights: Path | None = None
    device: str = "auto"
    workers: int = 0
    resume: bool = True
    early_stopping: int | None = None
    show_progress: bool = True
    threads: int | None = None


def add_training_dropout(model: Hand3DActionTransformer, encoder_p: float, head_p: float) -> None:
    """The authors' extra train-time dropouts, without new parameters (eval is unaffected)."""
    model.mlp[0].p = head_p
    if encoder_p > 0:
        for layer in model.encoder_layers:
            layer.register_forward_hook(lambda m, args, out, p=encoder_p: F.dropout(out, p, m.training))


def action_split(cfg: ActionTrainConfig, split: str) -> list[h2o.ActionClip]:
    clips = h2o.read_action_split(h2o.split_file(cfg.splits or cfg.data, "action", split))
    if not clips:
        raise TrainingError(f"the {split} action split is empty")
    return clips


def clips_dataset(cfg: ActionTrainConfig, split: str, train: bool) -> ActionClips:
    clips = action_split(cfg, split)
    return ActionClips(cfg.data, clips, train=train, pose_source=cfg.pose_source, object_source=cfg.object_source,
                       pose_root=cfg.pose_root, pose_folder=cfg.pose_folder, detector_folder=cfg.detector_folder,
                       augmentation=ActionAugmentation(vanish_p=cfg.vanish_p), seed=cfg.seed,
                       progress=progress(len(clips), cfg.show_progress))


@torch.no_grad()
def predict(model: nn.Module, loader: DataLoader, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(logits (N,36), labels (N,), ids (N,)) over a loader, in eval mode."""
    model.eval()
    logits, labels, ids = [], [], []
    for batch in loader:
        logits.append(model(batch["frames"].to(device)).cpu())
        labels.append(batch["label"])
        ids.append(batch["id"])
    return torch.cat(logits), torch.cat(labels), torch.cat(ids)


def train_action(cfg: ActionTrainConfig) -> dict:
    """Run (or resume) an action training; returns the last epoch's record plus epochs_run."""
    device, out = start_run(cfg.threads, cfg.seed, cfg.device, cfg.out)
    train_set = clips_dataset(cfg, "train", train=cfg.augment)
    if not cfg.augment:
        train_set.train = False
    val_set = clips_dataset(cfg, "val", train=False)
    if any(c.label is None for c in val_set.clips):
        raise TrainingError("the validation split has no labels (is it the hidden test list?)")
    model, _ = build_action_transformer(cfg.init_weights)
    model = model.to(device)
    add_training_dropout(model, cfg.encoder_dropout, cfg.head_dropout)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def step(batch: dict) -> BatchResult:
        logits = model(batch["frames"].to(device))
        labels = batch["label"].to(device)
        loss = F.cross_entropy(logits, labels)
        return BatchResult(loss, len(labels), {"loss": float(loss.detach()) * len(labels),
                                               "accuracy": int((logits.argmax(1) == labels).sum())})

    def validate(loader: DataLoader) -> dict[str, float]:
        logits, labels, _ = predict(model, loader, device)
        return {"val_loss": float(F.cross_entropy(logits, labels)),
                "val_accuracy": float((logits.argmax(1) == labels).float().mean())}

    summary = run_epochs(cfg, out, model, optimizer, train_set, val_set, step, validate,
                         BestBy("val_accuracy", lower_is_better=False), bar_over="epochs")  # clips are tiny
    if cfg.show_progress and summary["epochs_run"]:
        print(f"best val accuracy {summary['best_val_accuracy']:.4f}; checkpoint in {out}", file=sys.stderr)
    return summary
