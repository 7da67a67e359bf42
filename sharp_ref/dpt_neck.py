"""DPT-Hybrid's neck and depth head: reassemble the encoder's features into maps, fuse them deepest
first (RefineNet style), and turn the fused map into relative inverse depth.

Kept apart from the encoder (`sharp_ref.dpt_vit_hybrid`) because this is the part DPT adds on top of
a backbone; keys are the Hugging Face `neck.*` / `head.*` ones.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sharp_ref.dpt_vit_hybrid import GRID, HIDDEN

NECK_WIDTHS = (256, 512, 768, 768)
FUSION = 256


class ReassembleLayer(nn.Module):
    """1x1 conv on the token map, then a 3x3/2 conv for the deepest stage (factor 0.5), else nothing."""

    def __init__(self, channels: int, downsample: bool) -> None:
        super().__init__()
        self.projection = nn.Conv2d(HIDDEN, channels, 1)
        self.resize = nn.Conv2d(channels, channels, 3, stride=2, padding=1) if downsample else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.resize(self.projection(x))


class ReassembleStage(nn.Module):
    """Stages 0-1 pass BiT maps through; stages 2-3 turn tokens into (768,24,24) maps via readout "project".

    Readout project: concat(patch token, CLS) on channels -> Linear 1536->768 -> GELU. Indices 0 and 1 are
    parameter-free placeholders so the checkpoint's indices 2 and 3 line up.
    """

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [nn.Identity(), nn.Identity(),
             ReassembleLayer(NECK_WIDTHS[2], downsample=False), ReassembleLayer(NECK_WIDTHS[3], downsample=True)]
        )
        self.readout_projects = nn.ModuleList(
            [nn.Identity(), nn.Identity()] + [nn.Sequential(nn.Linear(2 * HIDDEN, HIDDEN), nn.GELU()) for _ in range(2)]
        )

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        out = list(features[:2])
        for i in (2, 3):
            tokens = features[i]
            cls, patches = tokens[:, :1], tokens[:, 1:]
            x = self.readout_projects[i](torch.cat([patches, cls.expand_as(patches)], dim=-1))
            out.append(self.layers[i](x.transpose(1, 2).unflatten(2, (GRID, GRID))))
        return out


class ResidualConvUnit(nn.Module):
    """x + conv2(ReLU(conv1(ReLU(x)))) with biased 3x3 convs (HF DPTPreActResidualLayer, no BN).

    Depth Anything's head is a DPT head too and uses this unit at its own width.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.convolution1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.convolution2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.convolution2(F.relu(self.convolution1(F.relu(x))))


def upsample2x(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class FusionLayer(nn.Module):
    """1x1(up2x(RCU2(x + RCU1(skip)))); the deepest layer has no skip and never uses its RCU1."""

    def __init__(self) -> None:
        super().__init__()
        self.projection = nn.Conv2d(FUSION, FUSION, 1)
        self.residual_layer1 = ResidualConvUnit(FUSION)
        self.residual_layer2 = ResidualConvUnit(FUSION)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if skip is not None:
            x = x + self.residual_layer1(skip)
        return self.projection(upsample2x(self.residual_layer2(x)))


class FusionStage(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList(FusionLayer() for _ in range(4))

    def forward(self, maps: list[torch.Tensor]) -> torch.Tensor:
        deepest_first = maps[::-1]
        x = self.layers[0](deepest_first[0])
        for layer, skip in zip(self.layers[1:], deepest_first[1:]):
            x = layer(x, skip)
        return x


class Neck(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.reassemble_stage = ReassembleStage()
        self.convs = nn.ModuleList(nn.Conv2d(c, FUSION, 3, padding=1, bias=False) for c in NECK_WIDTHS)
        self.fusion_stage = FusionStage()

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        maps = self.reassemble_stage(features)
        return self.fusion_stage([conv(m) for conv, m in zip(self.convs, maps)])


class DepthHead(nn.Module):
    """3x3 256->128, 2x up, 3x3 128->32, ReLU, 1x1 32->1, ReLU (non-negative inverse depth)."""

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Sequential(
            nn.Conv2d(FUSION, FUSION // 2, 3, padding=1),
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            nn.Conv2d(FUSION // 2, 32, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 1, 1),
            nn.ReLU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(x).squeeze(1)
