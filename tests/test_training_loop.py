"""The shared epoch loop (sharp_ref.training.loop) on a toy model with scripted validation scores.

The trainers' own tests (test_training.py) show that real runs learn; these pin the loop's rules with
worked answers: per-sample averaging of batch sums, which epoch becomes `checkpoint_best.pth` (ties go
to the later epoch, a non-finite score never wins), early stopping, resume and the non-finite-loss guard.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from torch import nn
from torch.utils.data import Dataset

from sharp_ref.training import BEST_NAME, METRICS_NAME, TrainingError, read_metrics
from sharp_ref.training.loop import BatchResult, BestBy, run_epochs


@dataclass
class ToyConfig:
    epochs: int = 6
    batch_size: int = 2
    lr: float = 0.1
    milestones: tuple[int, ...] = (2,)
    gamma: float = 0.5
    seed: int = 0
    workers: int = 0
    resume: bool = True
    early_stopping: int | None = None
    show_progress: bool = False


class Numbers(Dataset):
    """Samples 0..n-1 as float tensors; records the epochs it was told about."""

    def __init__(self, n: int) -> None:
        self.n, self.epochs = n, []

    def set_epoch(self, epoch: int) -> None:
        self.epochs.append(epoch)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        return {"x": torch.tensor([float(i)])}


def run(tmp_path, scores, cfg=None, loss=None, lower_is_better=True):
    """Train nn.Linear(1, 1) with the scripted val scores; returns (summary, model, weights after each epoch)."""
    torch.manual_seed(0)
    model = nn.Linear(1, 1)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    scripted = iter(scores)
    weights = []

    def step(batch: dict) -> BatchResult:
        x = batch["x"]
        value = (model(x) ** 2).mean() if loss is None else loss
        return BatchResult(value, len(x), {"x": float(x.sum()), "samples": float(len(x))})

    def validate(loader) -> dict[str, float]:
        weights.append(model.weight.detach().clone())
        return {"val_score": next(scripted)}

    summary = run_epochs(cfg or ToyConfig(), tmp_path, model, optimizer, Numbers(5), Numbers(3), step, validate,
                         BestBy("val_score", lower_is_better))
    return summary, model, weights


def test_batch_sums_are_averaged_per_sample_and_lr_follows_the_schedule(tmp_path):
    summary, _, _ = run(tmp_path, [1.0, 1.0, 1.0], ToyConfig(epochs=3))
    log = read_metrics(tmp_path / METRICS_NAME)
    assert [r["epoch"] for r in log] == [0, 1, 2] and summary["epochs_run"] == 3
    assert all(r["train_x"] == 2.0 and r["train_samples"] == 1.0 for r in log)  # mean of 0..4 over 2+2+1 batches
    assert [r["lr"] for r in log] == [0.1, 0.1, 0.05]  # halved from epoch 2


def test_best_checkpoint_ties_go_later_and_early_stopping_counts_stale_epochs(tmp_path):
    # lower is better: 3 (best), 2 (best), 2 (tie: best, the later one), 5 (stale 1), 4 (stale 2 > 1: stop)
    summary, model, weights = run(tmp_path, [3.0, 2.0, 2.0, 5.0, 4.0, 1.0], ToyConfig(early_stopping=1))
    log = read_metrics(tmp_path / METRICS_NAME)
    assert [r["improved"] for r in log] == [True, True, True, False, False]
    assert summary["epochs_run"] == 5 and summary["best_val_score"] == 2.0 and summary["epoch"] == 4
    best = torch.load(tmp_path / BEST_NAME, weights_only=True)
    assert torch.equal(best["weight"], weights[2]) and not torch.equal(best["weight"], weights[1])


def test_higher_is_better_and_non_finite_scores_never_win(tmp_path):
    summary, _, _ = run(tmp_path, [0.5, math.nan, 0.5, 0.25], ToyConfig(epochs=4), lower_is_better=False)
    log = read_metrics(tmp_path / METRICS_NAME)
    assert [r["improved"] for r in log] == [True, False, True, False]
    assert summary["best_val_score"] == 0.5


def test_resume_continues_the_log_and_the_best(tmp_path):
    run(tmp_path, [2.0, 1.0], ToyConfig(epochs=2))
    summary, _, _ = run(tmp_path, [1.5, 0.5], ToyConfig(epochs=4))  # epochs 2 and 3 only
    log = read_metrics(tmp_path / METRICS_NAME)
    assert [r["epoch"] for r in log] == [0, 1, 2, 3] and summary["epochs_run"] == 2
    assert [r["best_val_score"] for r in log] == [2.0, 1.0, 1.0, 0.5]  # 1.5 does not beat the resumed best


def test_non_finite_loss_stops_with_one_message(tmp_path):
    with pytest.raises(TrainingError, match=r"epoch 0: the loss is not finite \(nan\); lower the lr"):
        run(tmp_path, [1.0], ToyConfig(epochs=1), loss=torch.tensor(math.nan, requires_grad=True))
