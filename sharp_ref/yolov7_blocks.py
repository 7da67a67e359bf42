"""YOLOv7's building blocks (`models.common` of WongKinYiu/yolov7), one class per official module name.

Kept apart from the cfg tables (`sharp_ref.yolov7`) so the rows read like the yaml they come from.
Each block's attribute names are the official ones, so checkpoints load key for key, and each knows
how to `fuse()` itself (conv+BN, RepConv branches) the way the official `Model.fuse()` does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

BN_EPS = 1e-3  # official initialize_weights sets this on every BatchNorm2d
BN_MOMENTUM = 0.03


def _bn(c: int) -> nn.BatchNorm2d:
    return nn.BatchNorm2d(c, eps=BN_EPS, momentum=BN_MOMENTUM)


@torch.no_grad()
def _fold_bn(weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight/bias with a following eval-mode BatchNorm folded in."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = weight * scale.reshape(-1, 1, 1, 1)
    b = bn.bias - bn.running_mean * scale
    if bias is not None:
        b = b + bias * scale
    return w, b


class Conv(nn.Module):
    """Bias-free conv (pad k//2) -> BN -> activation; after `fuse()` a biased conv -> activation."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, act: nn.Module | None = None):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, bias=False)
        self.bn: nn.BatchNorm2d | None = _bn(c2)
        self.act = act if act is not None else nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return self.act(x)

    @torch.no_grad()
    def fuse(self) -> None:
        if self.bn is None:
            return
        w, b = _fold_bn(self.conv.weight, self.conv.bias, self.bn)
        fused = nn.Conv2d(self.conv.in_channels, self.conv.out_channels, self.conv.kernel_size,
                          self.conv.stride, self.conv.padding, bias=True).to(w.dtype)
        fused.weight.copy_(w)
        fused.bias.copy_(b)
        self.conv = fused
        self.bn = None


class Concat(nn.Module):
    """Channel concatenation in `from` order."""

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(xs, 1)


class MP(nn.Module):
    """2x2 stride-2 max-pool (down-sampling)."""

    def __init__(self):
        super().__init__()
        self.m = nn.MaxPool2d(kernel_size=2, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class SP(nn.Module):
    """k x k stride-1 max-pool that keeps the size (tiny's SPP)."""

    def __init__(self, k: int):
        super().__init__()
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class SPPCSPC(nn.Module):
    """yolov7's spatial pyramid pooling in a CSP block (row 51)."""

    def __init__(self, c1: int, c2: int, pools: Sequence[int] = (5, 9, 13)):
        super().__init__()
        c_ = c2  # hidden width = 2 * c2 * 0.5 in the official code
        self.cv1 = Conv(c1, c_, 1)
        self.cv2 = Conv(c1, c_, 1)
        self.cv3 = Conv(c_, c_, 3)
        self.cv4 = Conv(c_, c_, 1)
        self.m = nn.ModuleList(nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2) for k in pools)
        self.cv5 = Conv(4 * c_, c_, 1)
        self.cv6 = Conv(c_, c_, 3)
        self.cv7 = Conv(2 * c_, c2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.cv4(self.cv3(self.cv1(x)))
        y1 = self.cv6(self.cv5(torch.cat([x1] + [pool(x1) for pool in self.m], 1)))
        return self.cv7(torch.cat((y1, self.cv2(x)), 1))


class RepConv(nn.Module):
    """act(3x3 conv+BN + 1x1 conv+BN); `fuse()` sums both into one 3x3 `rbr_reparam`.

    The identity branch of RepVGG needs c_in == c_out, which no yolov7 row has, so it is not built.
    """

    def __init__(self, c1: int, c2: int, k: int = 3, s: int = 1):
        super().__init__()
        if c1 == c2 and s == 1:
            raise ValueError("RepConv with an identity branch (c1 == c2, stride 1) is not part of yolov7")
        self.act = nn.SiLU()
        self.rbr_dense: nn.Sequential | None = nn.Sequential(nn.Conv2d(c1, c2, k, s, k // 2, bias=False), _bn(c2))
        self.rbr_1x1: nn.Sequential | None = nn.Sequential(nn.Conv2d(c1, c2, 1, s, 0, bias=False), _bn(c2))
        self.rbr_reparam: nn.Conv2d | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.rbr_reparam is not None:
            return self.act(self.rbr_reparam(x))
        return self.act(self.rbr_dense(x) + self.rbr_1x1(x))

    @torch.no_grad()
    def fuse(self) -> None:
        if self.rbr_reparam is not None:
            return
        dense, one = self.rbr_dense[0], self.rbr_1x1[0]
        w3, b3 = _fold_bn(dense.weight, None, self.rbr_dense[1])
        w1, b1 = _fold_bn(one.weight, None, self.rbr_1x1[1])
        pad = (dense.kernel_size[0] - 1) // 2
        w = w3 + F.pad(w1, [pad, pad, pad, pad])
        fused = nn.Conv2d(dense.in_channels, dense.out_channels, dense.kernel_size, dense.stride,
                          dense.padding, bias=True).to(w.dtype)
        fused.weight.copy_(w)
        fused.bias.copy_(b3 + b1)
        self.rbr_reparam = fused
        self.rbr_dense = None
        self.rbr_1x1 = None
