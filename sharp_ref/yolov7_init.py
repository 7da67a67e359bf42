"""Deterministic stand-in weights for an untrained YOLOv7, and the seeded images they are fitted on.

An export without a checkpoint still needs a detector whose outputs depend on the image and whose
parity check is meaningful; plain random weights give neither (see `init_untrained`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import LETTERBOX_PAD_VALUE
from sharp_ref.yolov7_blocks import Conv, RepConv

if TYPE_CHECKING:
    from sharp_ref.yolov7 import YOLOv7


def calibration_images(size: int, seed: int = 0) -> torch.Tensor:
    """A small seeded batch spanning what a detector sees: pixel noise, smooth blobs, flat grey (the
    letterbox pad) and a hard-edged two-tone frame."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, 3, size, size, generator=g)
    smooth = torch.zeros(1, 3, size, size)
    for cell in (8, 32, 128):
        n = max(size // cell, 1)
        smooth += F.interpolate(torch.rand(1, 3, n, n, generator=g), size=(size, size), mode="bilinear",
                                align_corners=False)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    grey = torch.full((1, 3, size, size), LETTERBOX_PAD_VALUE / 255)
    edges = torch.zeros(1, 3, size, size)
    edges[..., : size // 3, :] = 1.0
    edges[..., :, size // 2 :] = 0.6
    return torch.cat((noise, smooth, grey, edges))


@torch.no_grad()
def init_untrained(model: YOLOv7, seed: int = 0, logit_std: float = 2.0, gain: float = 1.0,
                   calibration_size: int = 192) -> None:
    """Deterministic weights whose outputs depend on the image without amplifying rounding noise.

    Random nets whose BN statistics are fitted per channel are chaotic (dividing by small fitted
    variances): a new image moves the logits far and fp32 noise becomes pixels. So each conv feeding
    a BN gets normal weights scaled to keep the variance through conv+act (times `gain`: below 1 the
    signal fades under the biases and the output ignores the image); each BN subtracts the
    per-channel mean it sees on `calibration_images` (else the DC part drowns the image) but gets a
    random variance in [0.5, 2] and scale in [0.8, 1.2] (folding them is still exercised); the head
    convs are rescaled so raw logits have std `logit_std`; the official bias priors go on top.
    """
    g = torch.Generator().manual_seed(seed)

    def uniform(n: int, lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=g)

    # E[act(x)^2] for x ~ N(0, 1): what keeps a conv+BN+act layer's output variance at its input's.
    second_moment = 0.5046 if model.variant == "yolov7-tiny" else 0.3555  # LeakyReLU(0.1) / SiLU

    def scaled_normal(conv: nn.Conv2d, scale: float) -> None:
        fan_in = conv.weight[0].numel()
        conv.weight.copy_(torch.randn(conv.weight.shape, generator=g) * (scale / math.sqrt(fan_in * second_moment)))

    def centre(bn: nn.BatchNorm2d, inputs: tuple[torch.Tensor]) -> None:
        n = bn.num_features
        bn.running_mean.copy_(inputs[0].mean((0, 2, 3)))
        bn.running_var.copy_(uniform(n, 0.5, 2.0))
        bn.weight.copy_(torch.sqrt(bn.running_var + bn.eps) * uniform(n, 0.8, 1.2))
        bn.bias.copy_(0.05 * torch.randn(n, generator=g))

    bns = []
    for m in model.modules():
        if isinstance(m, Conv):
            scaled_normal(m.conv, gain)
            bns.append(m.bn)
        elif isinstance(m, RepConv):
            for branch in (m.rbr_dense, m.rbr_1x1):
                scaled_normal(branch[0], gain / math.sqrt(2.0))
                bns.append(branch[1])
    head = model.head
    for conv in head.m:
        nn.init.zeros_(conv.bias)
    raw: list[torch.Tensor] = []
    hooks = [bn.register_forward_pre_hook(centre) for bn in bns]  # fitted just before first use,
    hooks += [conv.register_forward_hook(lambda _m, _i, out: raw.append(out)) for conv in head.m]  # so one pass
    model.eval()
    model(calibration_images(calibration_size, seed))
    for h in hooks:
        h.remove()
    for conv, out in zip(head.m, raw):
        conv.weight.mul_(logit_std / out.std().clamp_min(1e-6))
    head.add_bias_priors()
