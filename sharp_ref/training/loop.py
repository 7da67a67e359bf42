"""The epoch loop both trainers run: resume, schedule, batches, validation, best checkpoint, log, stop.

Pose and action training differ only in what a batch step computes, how validation scores an epoch
and which metric picks the best checkpoint; everything around that (resume from `last.pth`, the step
learning rate, the seeded shuffle per epoch, finite-loss guard, backward and optimiser step, the
metrics log, `checkpoint_best.pth`, early stopping) is here once, so both trainers behave alike.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from sharp_ref.training import (
    METRICS_NAME,
    MetricsLog,
    TrainingError,
    load_last,
    progress,
    restore,
    save_best,
    save_last,
    set_lr,
    step_lr,
)

SHUFFLE_SEED_STRIDE = 100003  # epoch e of a run seeded s shuffles with seed s * stride + e


class LoopConfig(Protocol):
    """The fields of a training config the loop reads (both trainers' configs have them)."""

    epochs: int
    batch_size: int
    lr: float
    milestones: tuple[int, ...]
    gamma: float
    seed: int
    workers: int
    resume: bool
    early_stopping: int | None
    show_progress: bool


@dataclass
class BatchResult:
    """What one training step gives the loop: the loss to minimise and per-batch sums for the log.

    `sums` are totals over the batch (a mean loss times `size`, or a count); the loop divides their
    epoch totals by the number of samples seen and logs them as `train_<name>`.
    """

    loss: torch.Tensor
    size: int
    sums: dict[str, float]


@dataclass(frozen=True)
class BestBy:
    """The validation metric that picks `checkpoint_best.pth`; ties go to the later epoch."""

    metric: str
    lower_is_better: bool

    def initial(self) -> float:
        return math.inf if self.lower_is_better else -math.inf

    def improves(self, value: float, best: float) -> bool:
        if not math.isfinite(value):
            return False
        return value <= best if self.lower_is_better else value >= best


def plain_config(cfg: Any) -> dict:
    """A dataclass config as JSON-able primitives (paths as strings), safe inside a weights_only file."""
    out = {}
    for k, v in asdict(cfg).items():
        if isinstance(v, Path):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        if v is None or isinstance(v, (str, int, float, bool, list)):
            out[k] = v
    return out


def run_epochs(cfg: LoopConfig, out: Path, model: nn.Module, optimizer: torch.optim.Optimizer, train_set: Dataset,
               val_set: Dataset, step: Callable[[dict], BatchResult],
               validate: Callable[[DataLoader], dict[str, float]], best_by: BestBy, *,
               train_mode: Callable[[], None] | None = None, scaler: torch.amp.GradScaler | None = None,
               bar_over: str = "samples", describe: Callable[[dict], str] | None = None) -> dict:
    """Train from the resume point (or epoch 0) to `cfg.epochs`; returns the last record plus `epochs_run`.

    `step(batch)` runs the forward pass and the loss; `validate(val_loader)` returns the epoch's `val_*`
    metrics, `best_by.metric` among them. `train_mode` puts the model in training mode (default
    `model.train()`); `scaler` is a GradScaler for mixed precision (default: a disabled one, plain fp32).
    The progress bar runs over samples each epoch (`bar_over="samples"`) or over epochs (`"epochs"`);
    `describe(record)`, when given, prints one line per epoch on stderr.
    """
    if bar_over not in ("samples", "epochs"):
        raise ValueError(f"bar_over must be 'samples' or 'epochs', not {bar_over!r}")
    scaler = scaler if scaler is not None else torch.amp.GradScaler("cuda", enabled=False)
    start, best, stale = 0, best_by.initial(), 0
    state = load_last(out) if cfg.resume else None
    if state is not None:
        restore(state, model, optimizer)
        start, best, stale = int(state["epoch"]) + 1, float(state["best"]), int(state.get("stale", 0))
    log = MetricsLog(out / METRICS_NAME, truncate_after_epoch=start - 1 if state is not None else None)
    val_loader = DataLoader(val_set, cfg.batch_size, shuffle=False, num_workers=cfg.workers)
    best_key = f"best_{best_by.metric}"
    summary: dict = {"epochs_run": 0, best_key: best}
    epoch_bar = progress(cfg.epochs - start, cfg.show_progress) if bar_over == "epochs" else None
    for epoch in range(start, cfg.epochs):
        t0 = time.monotonic()
        lr = step_lr(cfg.lr, epoch, cfg.milestones, cfg.gamma)
        set_lr(optimizer, lr)
        train_set.set_epoch(epoch)
        shuffle = torch.Generator().manual_seed(cfg.seed * SHUFFLE_SEED_STRIDE + epoch)
        loader = DataLoader(train_set, cfg.batch_size, shuffle=True, generator=shuffle, num_workers=cfg.workers)
        (train_mode or model.train)()
        sample_bar = progress(len(train_set), cfg.show_progress) if epoch_bar is None else None
        sums, seen = train_epoch(loader, step, optimizer, scaler, epoch, sample_bar)
        record = {"epoch": epoch, "lr": lr, **{f"train_{k}": v / max(1, seen) for k, v in sums.items()}}
        record.update(validate(val_loader))
        improved = best_by.improves(record[best_by.metric], best)
        if improved:
            best, stale = record[best_by.metric], 0
            save_best(model, out)
        else:
            stale += 1
        record.update({best_key: best, "improved": improved, "seconds": round(time.monotonic() - t0, 3)})
        save_last(out, model, optimizer, epoch, best, {"stale": stale, "config": plain_config(cfg)})
        log.write(record)
        summary = {**record, "epochs_run": summary["epochs_run"] + 1}
        if epoch_bar is not None:
            epoch_bar.update(epoch - start + 1)
        if describe is not None and cfg.show_progress:
            print(describe(record), file=sys.stderr)
        if cfg.early_stopping is not None and stale > cfg.early_stopping:
            break
    if epoch_bar is not None:
        epoch_bar.close()
    return summary


def train_epoch(loader: DataLoader, step: Callable[[dict], BatchResult], optimizer: torch.optim.Optimizer,
                scaler: torch.amp.GradScaler, epoch: int, bar=None) -> tuple[dict[str, float], int]:
    """One pass over `loader`: step, refuse a non-finite loss, backward, optimiser step; (sums, samples seen)."""
    sums: dict[str, float] = {}
    seen = 0
    for batch in loader:
        result = step(batch)
        if not torch.isfinite(result.loss):
            raise TrainingError(f"epoch {epoch}: the loss is not finite ({float(result.loss.detach())}); lower the lr")
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(result.loss).backward()
        scaler.step(optimizer)
        scaler.update()
        for k, v in result.sums.items():
            sums[k] = sums.get(k, 0.0) + v
        seen += result.size
        if bar is not None:
            bar.update(seen)
    if bar is not None:
        bar.close()
    return sums, seen
