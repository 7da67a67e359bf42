"""YOLOv7's detection heads and their decoding: Detect (deploy form) and IDetect (training form).

The head is the one part whose output has a meaning outside the network (boxes in input pixels),
so it lives apart from the backbone blocks; `decode_level` is also the reference the exported
graph and the tests check the decoding against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

STRIDES: tuple[int, int, int] = (8, 16, 32)
NUM_ANCHORS = 3


class ImplicitA(nn.Module):
    """Learned additive per-channel offset (YOLOR implicit knowledge)."""

    def __init__(self, c: int):
        super().__init__()
        self.implicit = nn.Parameter(torch.zeros(1, c, 1, 1))
        nn.init.normal_(self.implicit, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.implicit + x


class ImplicitM(nn.Module):
    """Learned multiplicative per-channel scale (YOLOR implicit knowledge)."""

    def __init__(self, c: int):
        super().__init__()
        self.implicit = nn.Parameter(torch.ones(1, c, 1, 1))
        nn.init.normal_(self.implicit, mean=1.0, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.implicit * x


def decode_level(raw: torch.Tensor, anchor_grid: torch.Tensor, stride: int) -> torch.Tensor:
    """Raw head output (B, na, ny, nx, no) -> (B, na*ny*nx, no) boxes in input pixels, sigmoid scores.

    Same arithmetic as the official eval branch, written without in-place writes so it traces cleanly.
    """
    _, na, ny, nx, _ = raw.shape
    y = raw.sigmoid()
    gy, gx = torch.meshgrid(torch.arange(ny, device=raw.device), torch.arange(nx, device=raw.device),
                            indexing="ij")
    grid = torch.stack((gx, gy), 2).view(1, 1, ny, nx, 2).to(raw.dtype)
    xy = (y[..., 0:2] * 2.0 - 0.5 + grid) * stride
    wh = (y[..., 2:4] * 2) ** 2 * anchor_grid.view(1, na, 1, 1, 2)
    return torch.cat((xy, wh, y[..., 4:]), -1).flatten(1, 3)


class Detect(nn.Module):
    """Deploy head: one 1x1 conv per level; buffers `anchors` (grid units) and `anchor_grid` (pixels)."""

    def __init__(self, nc: int, anchors_px: torch.Tensor, ch: Sequence[int]):
        super().__init__()
        self.nc = nc
        self.no = nc + 5
        self.nl = len(ch)
        self.na = NUM_ANCHORS
        self.stride = STRIDES
        a = anchors_px.float().view(self.nl, self.na, 2)
        self.register_buffer("anchors", a / torch.tensor(STRIDES, dtype=torch.float32).view(-1, 1, 1))
        self.register_buffer("anchor_grid", a.clone().view(self.nl, 1, self.na, 1, 1, 2))
        self.m = nn.ModuleList(nn.Conv2d(c, self.no * self.na, 1) for c in ch)

    def level(self, i: int, x: torch.Tensor) -> torch.Tensor:
        return self.m[i](x)

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor | list[torch.Tensor]:
        raw = []
        for i, x in enumerate(xs):
            x = self.level(i, x)
            raw.append(x.unflatten(1, (self.na, self.no)).permute(0, 1, 3, 4, 2).contiguous())
        if self.training:
            return raw
        return torch.cat([decode_level(r, self.anchor_grid[i], self.stride[i]) for i, r in enumerate(raw)], 1)

    @torch.no_grad()
    def add_bias_priors(self) -> None:
        """The official fresh-model priors: few objects per cell, classes near uniform."""
        for conv, s in zip(self.m, self.stride):
            b = conv.bias.view(self.na, -1)
            b[:, 4] += math.log(8 / (640 / s) ** 2)
            b[:, 5:] += math.log(0.6 / (self.nc - 0.99)) if self.nc > 1 else 0.0

    def fuse(self) -> None:
        """Nothing to fold in the deploy head."""


class IDetect(Detect):
    """Training head: x + ia -> 1x1 conv -> times im. After `fuse()` the implicits live in the conv.

    As in the official code the fused module still holds `ia.*`/`im.*` (so a fused state dict has
    them) but never applies them again.
    """

    def __init__(self, nc: int, anchors_px: torch.Tensor, ch: Sequence[int]):
        super().__init__(nc, anchors_px, ch)
        self.ia = nn.ModuleList(ImplicitA(c) for c in ch)
        self.im = nn.ModuleList(ImplicitM(self.no * self.na) for _ in ch)
        self.fused = False

    def level(self, i: int, x: torch.Tensor) -> torch.Tensor:
        if self.fused:
            return self.m[i](x)
        return self.im[i](self.m[i](self.ia[i](x)))

    @torch.no_grad()
    def fuse(self) -> None:
        """W' = m * W, b' = m * (b + W a): the deploy weights the training weights stand for."""
        if self.fused:
            return
        for conv, a, m in zip(self.m, self.ia, self.im):
            w = conv.weight
            conv.bias.add_((w.flatten(1) @ a.implicit.flatten()).to(conv.bias.dtype))
            scale = m.implicit.flatten()
            conv.bias.mul_(scale)
            w.mul_(scale.view(-1, 1, 1, 1))
        self.fused = True
