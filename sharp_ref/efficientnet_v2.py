"""EfficientNetV2-S feature trunk, written here with torchvision's state-dict layout.

`features.<k>` keys match torchvision's `efficientnet_v2_s` one for one, so its ImageNet checkpoint
(`efficientnet_v2_s-*.pth`) loads unchanged and the SHARP pose net finds its trunk at
`backbone.backbone.0.<k>`. Facts the keys do not show: BN eps 1e-3, SiLU, bias-free convs except in SE,
SE squeeze = block input channels // 4, residual only when stride 1 and in == out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

BN_EPS = 1e-3


@dataclass(frozen=True)
class StageConfig:
    fused: bool  # FusedMBConv (stages 1-3) or MBConv (4-6)
    expand: int
    stride: int
    in_ch: int
    out_ch: int
    layers: int


# torchvision's efficientnet_v2_s stage table (kernel 3 everywhere).
V2_S: tuple[StageConfig, ...] = (
    StageConfig(True, 1, 1, 24, 24, 2),
    StageConfig(True, 4, 2, 24, 48, 4),
    StageConfig(True, 4, 2, 48, 64, 4),
    StageConfig(False, 4, 2, 64, 128, 6),
    StageConfig(False, 6, 1, 128, 160, 9),
    StageConfig(False, 6, 2, 160, 256, 15),
)
STEM_CH = 24
HEAD_CH = 1280
STOCHASTIC_DEPTH = 0.2


def conv_bn(cin: int, cout: int, k: int, stride: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
    """Conv (bias-free, padding (k-1)/2) + BN (eps 1e-3) [+ SiLU], keys `0.*`, `1.*`."""
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout, eps=BN_EPS),
    ]
    if act:
        layers.append(nn.SiLU(inplace=True))
    return nn.Sequential(*layers)


class SqueezeExcitation(nn.Module):
    def __init__(self, ch: int, squeeze: int) -> None:
        super().__init__()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(ch, squeeze, 1)
        self.fc2 = nn.Conv2d(squeeze, ch, 1)
        self.activation = nn.SiLU(inplace=True)
        self.scale_activation = nn.Sigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.scale_activation(self.fc2(self.activation(self.fc1(self.avgpool(x)))))
        return x * s


class StochasticDepth(nn.Module):
    """Drops the whole residual branch per sample in training ("row" mode); identity in eval."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.empty((x.shape[0],) + (1,) * (x.ndim - 1), device=x.device, dtype=x.dtype).bernoulli_(keep)
        return x * mask / keep


class FusedMBConv(nn.Module):
    def __init__(self, cin: int, cout: int, expand: int, stride: int, sd_prob: float) -> None:
        super().__init__()
        self.use_res = stride == 1 and cin == cout
        mid = cin * expand
        if expand != 1:
            self.block = nn.Sequential(conv_bn(cin, mid, 3, stride), conv_bn(mid, cout, 1, act=False))
        else:
            self.block = nn.Sequential(conv_bn(cin, cout, 3, stride))
        self.stochastic_depth = StochasticDepth(sd_prob)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + self.stochastic_depth(y) if self.use_res else y


class MBConv(nn.Module):
    def __init__(self, cin: int, cout: int, expand: int, stride: int, sd_prob: float) -> None:
        super().__init__()
        self.use_res = stride == 1 and cin == cout
        mid = cin * expand
        self.block = nn.Sequential(
            conv_bn(cin, mid, 1),
            conv_bn(mid, mid, 3, stride, groups=mid),
            SqueezeExcitation(mid, max(1, cin // 4)),
            conv_bn(mid, cout, 1, act=False),
        )
        self.stochastic_depth = StochasticDepth(sd_prob)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.block(x)
        return x + self.stochastic_depth(y) if self.use_res else y


def efficientnet_v2_s_features(stochastic_depth: float = STOCHASTIC_DEPTH) -> nn.Sequential:
    """The `features` Sequential: stem, six stages, 1x1 head to 1280 channels (stride 32)."""
    total = sum(s.layers for s in V2_S)
    layers: list[nn.Module] = [conv_bn(3, STEM_CH, 3, 2)]
    idx = 0
    for s in V2_S:
        blocks = []
        for i in range(s.layers):
            block = FusedMBConv if s.fused else MBConv
            cin = s.in_ch if i == 0 else s.out_ch
            blocks.append(block(cin, s.out_ch, s.expand, s.stride if i == 0 else 1, stochastic_depth * idx / total))
            idx += 1
        layers.append(nn.Sequential(*blocks))
    layers.append(conv_bn(V2_S[-1].out_ch, HEAD_CH, 1))
    return nn.Sequential(*layers)


def init_efficientnet(module: nn.Module) -> None:
    """torchvision's initialisation scheme (the caller seeds the generator for determinism)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class EfficientNetV2S(nn.Module):
    """Classifier form, only so torchvision's full ImageNet file loads with strict key matching."""

    def __init__(self, num_classes: int = 1000) -> None:
        super().__init__()
        self.features = efficientnet_v2_s_features()
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.classifier = nn.Sequential(nn.Dropout(0.2, inplace=True), nn.Linear(HEAD_CH, num_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(torch.flatten(self.avgpool(self.features(x)), 1))
