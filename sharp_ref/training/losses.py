"""SHARP's pose loss, as the authors' `EffHandEgoNetLoss3D` computes it (utils/loses.py, read not copied).

loss = 0.02 * handedness + 0.98 * (heatmap_iou + 0.3 * z_l1), where
- handedness = mean over the two hands of cross-entropy on the (absent, present) logits;
- heatmap_iou = mean over hands of 1 - mean_k (sum(t*p) + eps) / (sum(t^2) + sum(p^2) - sum(t*p) + eps),
  over the (sample, joint) maps of the hands selected;
- z_l1 = mean over hands of L1(z_pred, z_gt) in mm / 1000 (so metres), on the same hands.
The authors select the hands the network *predicts* present (argmax of the logits); `select="gt"` uses
the annotation instead. With no hand selected in a batch their mean of nothing is NaN (then skipped
by the AMP grad scaler); here such a hand term is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import JOINTS_PER_HAND

HANDEDNESS_WEIGHT = 0.02
HANDS_WEIGHT = 0.98
Z_WEIGHT = 0.3
IOU_EPS = 1e-6
SELECTIONS = ("predicted", "gt")


def iou_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = IOU_EPS) -> torch.Tensor:
    """1 - mean soft IoU of (N,J,h,w) heatmaps; 0 for an empty selection."""
    if pred.shape[0] == 0:
        return pred.sum() * 0.0
    inter = (pred * target).sum((-1, -2))
    union = (target**2).sum((-1, -2)) + (pred**2).sum((-1, -2)) - inter
    return 1.0 - ((inter + eps) / (union + eps)).mean()


def masked_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    if pred.shape[0] == 0:
        return pred.sum() * 0.0
    return F.l1_loss(pred, target)


@dataclass
class PoseLossParts:
    total: torch.Tensor
    handedness: torch.Tensor
    heatmap: torch.Tensor
    z_m: torch.Tensor  # L1 on z in metres

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("total", "handedness", "heatmap", "z_m")}


class SharpPoseLoss(nn.Module):
    def __init__(self, select: str = "predicted") -> None:
        super().__init__()
        if select not in SELECTIONS:
            raise ValueError(f"hand selection must be one of {', '.join(SELECTIONS)}, got {select!r}")
        self.select = select

    def forward(self, heatmaps: torch.Tensor, left: torch.Tensor, right: torch.Tensor, z: torch.Tensor,
                target_heatmaps: torch.Tensor, present: torch.Tensor, target_z: torch.Tensor) -> PoseLossParts:
        """Network outputs (heatmaps (B,42,h,w), logits (B,2) x2, z (B,42) mm) against targets
        (heatmaps, present (B,2) int64, z (B,42) mm)."""
        handedness = 0.5 * (F.cross_entropy(left, present[:, 0]) + F.cross_entropy(right, present[:, 1]))
        if self.select == "predicted":
            chosen = (left.argmax(1) != 0, right.argmax(1) != 0)
        else:
            chosen = (present[:, 0] != 0, present[:, 1] != 0)
        iou, zl = [], []
        for hand, keep in enumerate(chosen):
            j = slice(hand * JOINTS_PER_HAND, (hand + 1) * JOINTS_PER_HAND)
            iou.append(iou_loss(heatmaps[keep, j], target_heatmaps[keep, j]))
            zl.append(masked_l1(z[keep, j], target_z[keep, j]) / 1000.0)
        heatmap = 0.5 * (iou[0] + iou[1])
        z_m = 0.5 * (zl[0] + zl[1])
        total = HANDEDNESS_WEIGHT * handedness + HANDS_WEIGHT * (heatmap + Z_WEIGHT * z_m)
        return PoseLossParts(total, handedness, heatmap, z_m)
