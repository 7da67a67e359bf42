"""DPT-Hybrid (MiDaS v3.0), the pseudo-depth network SHARP uses, with the Hugging Face state-dict layout.

Written in plain torch so a user's `Intel/dpt-hybrid-midas` snapshot loads key for key (see
`sharp_ref.dpt_loading`) without transformers or timm. Structure, at the only size the HF model
accepts (384x384):

  `dpt.*`   the ViT-hybrid encoder, BiT-R50 stages + ViT-B/16 (`sharp_ref.dpt_vit_hybrid`)
  `neck.*`  reassemble: BiT stage-1/2 maps as they are, ViT blocks 8 and 11 via readout "project";
            3x3 convs to 256 -> RefineNet-style fusion, deepest first (`sharp_ref.dpt_neck`)
  `head.*`  convs, 2x up -> ReLU -> (B,384,384) (`sharp_ref.dpt_neck`)

This module assembles them, adds the input normalisation (`DepthStage`), the seeded untrained
initialisation and the builder. The output is relative inverse depth (larger = nearer),
affine-invariant, not metric.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from runtime.core.facts import DEPTH_INPUT_SIZE, DEPTH_MEAN, DEPTH_STD
from sharp_ref.dpt_loading import load_dpt_hybrid_weights
from sharp_ref.dpt_neck import DepthHead, Neck
from sharp_ref.dpt_vit_hybrid import DPTViTHybrid, StdConv2dSame, standardise_weight

INIT_SEED = 0
INIT_STD = 0.02


class DPTHybrid(nn.Module):
    """DPT-Hybrid depth estimation (HF `DPTForDepthEstimation` layout): (B,3,384,384) normalised -> (B,384,384).

    The input is RGB already normalised as (x - 0.5) / 0.5; `DepthStage` takes RGB in [0,1].
    Like the HF model it accepts only 384x384.
    """

    def __init__(self) -> None:
        super().__init__()
        self.dpt = DPTViTHybrid()
        self.neck = Neck()
        self.head = DepthHead()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[-3:]) != (3, DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE):
            raise ValueError(
                f"DPT-Hybrid takes (B,3,{DEPTH_INPUT_SIZE},{DEPTH_INPUT_SIZE}) input, got {tuple(x.shape)}"
            )
        return self.head(self.neck(self.dpt(x)))


class DepthStage(nn.Module):
    """RGB in [0,1] (B,3,384,384) -> relative inverse depth (B,384,384); applies (x - mean) / std itself."""

    def __init__(self, model: DPTHybrid) -> None:
        super().__init__()
        self.model = model
        self.register_buffer("mean", torch.tensor(DEPTH_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(DEPTH_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.model((image - self.mean) / self.std)


def fold_weight_standardisation(model: nn.Module) -> int:
    """Replace every standardised conv's weight by its standardised value; returns how many were folded.

    The forward is unchanged up to float rounding, but the state dict no longer equals the checkpoint's,
    so do this on the copy that is exported, after loading.
    """
    n = 0
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, StdConv2dSame) and m.standardise:
                m.weight.copy_(standardise_weight(m.weight))
                m.standardise = False
                n += 1
    return n


def init_dpt_hybrid(model: DPTHybrid, seed: int = INIT_SEED) -> None:
    """Deterministic stand-in for real weights, chosen so an untrained depth map has real spread.

    ViT, Linear and BiT weights N(0, 0.02) (BiT's scale is irrelevant under weight standardisation),
    the neck and head convs LeCun-normal N(0, 1/fan_in) so the signal neither dies nor explodes on the
    way to the head, biases 0, norm scales 1. The head's last bias is 1 so the final ReLU clamps few
    pixels: the untrained map is then roughly 0..6 with a standard deviation near 1.
    """
    g = torch.Generator().manual_seed(seed)
    lecun = {f"{name}.weight" for name, m in model.named_modules()
             if isinstance(m, nn.Conv2d) and not isinstance(m, StdConv2dSame) and not name.startswith("dpt.")}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias"):
                p.zero_()
            elif p.ndim == 1:  # GroupNorm / LayerNorm scale
                p.fill_(1.0)
            else:
                std = math.sqrt(1.0 / p[0].numel()) if name in lecun else INIT_STD
                p.copy_(torch.randn(p.shape, generator=g) * std)
        model.head.head[4].bias.fill_(1.0)


def build_dpt_hybrid(weights: str | Path | None = None) -> tuple[DPTHybrid, str]:
    """DPT-Hybrid in eval mode and the sha256 of its weights ("untrained" for the seeded init).

    `weights`: a Hugging Face model folder (config.json + model.safetensors or pytorch_model.bin), a single
    weights file in the HF layout, or the original MiDaS/DPT release file (`dpt_hybrid_384.pt`,
    `dpt_hybrid-midas-501f0c75.pt`); see `sharp_ref.dpt_loading`.
    """
    model = DPTHybrid()
    if weights is None:
        init_dpt_hybrid(model)
        return model.eval(), "untrained"
    tag = load_dpt_hybrid_weights(model, weights)  # strict: every parameter comes from the file
    return model.eval(), tag
