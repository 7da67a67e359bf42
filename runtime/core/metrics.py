"""The paper's metrics in numpy (no torch), so an ONNX evaluation needs only the runtime's dependencies.

MPJPE follows the SHARP authors' test code: per hand, the mean Euclidean joint error (mm) over the
frames where that hand is annotated and, when predicted presence is given, also predicted present;
"both" is the mean of the left and right figures (not pooled over joints).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.core.facts import JOINTS_PER_HAND, NUM_JOINTS


def joint_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N,42,D) predicted and true joints -> (N,42) Euclidean distances."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[1] != NUM_JOINTS:
        raise ValueError(f"expected matching (N,{NUM_JOINTS},D) arrays, got {pred.shape} and {gt.shape}")
    return np.sqrt(((pred - gt) ** 2).sum(-1))


@dataclass
class HandErrorAccumulator:
    """Streams MPJPE over batches: per hand, the sum of per-frame mean joint errors and the frame count."""

    sums: np.ndarray = field(default_factory=lambda: np.zeros(2))
    counts: np.ndarray = field(default_factory=lambda: np.zeros(2, np.int64))

    def update(self, pred: np.ndarray, gt: np.ndarray, gt_present: np.ndarray,
               pred_present: np.ndarray | None = None) -> None:
        """pred, gt (N,42,3) mm; gt_present, pred_present (N,2) for (left, right)."""
        err = joint_errors(pred, gt)
        valid = np.asarray(gt_present, bool).reshape(-1, 2)
        if pred_present is not None:
            valid = valid & np.asarray(pred_present, bool).reshape(-1, 2)
        for hand in range(2):
            per_frame = err[:, hand * JOINTS_PER_HAND:(hand + 1) * JOINTS_PER_HAND].mean(axis=1)
            self.sums[hand] += per_frame[valid[:, hand]].sum()
            self.counts[hand] += int(valid[:, hand].sum())

    def result(self) -> dict[str, float | int]:
        """{'left', 'right', 'both'} in the input unit (NaN where no frame counted) and the frame counts."""
        per = [self.sums[h] / self.counts[h] if self.counts[h] else float("nan") for h in range(2)]
        finite = [p for p in per if np.isfinite(p)]
        both = float(np.mean(finite)) if finite else float("nan")
        return {"left": float(per[0]), "right": float(per[1]), "both": both,
                "left_frames": int(self.counts[0]), "right_frames": int(self.counts[1])}


def mpjpe(pred: np.ndarray, gt: np.ndarray, gt_present: np.ndarray,
          pred_present: np.ndarray | None = None) -> dict[str, float | int]:
    """One-shot MPJPE per hand (see HandErrorAccumulator)."""
    acc = HandErrorAccumulator()
    acc.update(pred, gt, gt_present, pred_present)
    return acc.result()


def handedness_present(logits: np.ndarray) -> np.ndarray:
    """(N,2,2) handedness logits (hand x (absent, present)) -> (N,2) bool: argmax == 1."""
    return np.asarray(logits).argmax(-1) == 1


def top1_accuracy(logits_or_classes: np.ndarray, labels: np.ndarray) -> float:
    """Fraction of clips whose top-1 class equals the label; takes (N,C) logits or (N,) classes."""
    pred = np.asarray(logits_or_classes)
    if pred.ndim == 2:
        pred = pred.argmax(-1)
    labels = np.asarray(labels).reshape(-1)
    if pred.shape != labels.shape:
        raise ValueError(f"{pred.shape[0]} predictions for {labels.shape[0]} labels")
    if labels.size == 0:
        return float("nan")
    return float((pred == labels).mean())
