"""DPT-Hybrid's encoder: a BiT-R50 stem and stages feeding a ViT-B/16, in the Hugging Face key layout.

Plain torch, so `dpt.*` keys of an `Intel/dpt-hybrid-midas` snapshot load unchanged; the model that
wraps it is `sharp_ref.dpt_hybrid`. At 384x384:

  BiT-R50 stem + 3 stages (weight-standardised convs, TF "SAME" padding, GroupNorm)   -> 1024@24x24
  1x1 patch projection -> 576 tokens + CLS + position embeddings -> ViT-B/16 (12 pre-LN blocks)

It hands the neck four feature sets: BiT stage-1 and stage-2 maps, and the tokens after ViT blocks 8 and 11.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import DEPTH_INPUT_SIZE
from sharp_ref.attention import multi_head_attention

# Architecture values of the Intel/dpt-hybrid-midas config (facts in the project's dpt_hybrid notes).
HIDDEN = 768
LAYERS = 12
HEADS = 12
MLP_HIDDEN = 3072
PATCH = 16
GRID = DEPTH_INPUT_SIZE // PATCH  # 24
BIT_STEM = 64
BIT_DEPTHS = (3, 4, 9)
BIT_WIDTHS = (256, 512, 1024)
GROUPS = 32
VIT_TAPS = (8, 11)  # 0-based ViT blocks feeding reassemble stages 2 and 3, taken before the final LN
WS_EPS = 1e-8  # weight standardisation
GN_EPS = 1e-5
LN_EPS = 1e-12


def same_padding(size: int, kernel: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    """TF "SAME": total = max((ceil(n/s)-1)*s + (k-1)*d + 1 - n, 0), the smaller half first."""
    total = max((math.ceil(size / stride) - 1) * stride + (kernel - 1) * dilation + 1 - size, 0)
    return total // 2, total - total // 2


def pad_same(x: torch.Tensor, kernel: int, stride: int, dilation: int = 1) -> torch.Tensor:
    """Zero-pad for SAME. Sizes are Python ints, so an export freezes them into a constant Pad."""
    top, bottom = same_padding(int(x.shape[-2]), kernel, stride, dilation)
    left, right = same_padding(int(x.shape[-1]), kernel, stride, dilation)
    if top or bottom or left or right:
        x = F.pad(x, (left, right, top, bottom))
    return x


def standardise_weight(w: torch.Tensor, eps: float = WS_EPS) -> torch.Tensor:
    """Each output filter to mean 0 and unit biased variance over (in, kh, kw), as BiT does."""
    flat = w.reshape(w.shape[0], -1)
    mean = flat.mean(dim=1, keepdim=True)
    var = flat.var(dim=1, unbiased=False, keepdim=True)
    return ((flat - mean) / torch.sqrt(var + eps)).reshape_as(w)


class StdConv2dSame(nn.Conv2d):
    """Bias-free conv with weight standardisation and SAME padding (BiT / timm StdConv2dSame).

    `fold_weight_standardisation` stores the standardised weight and turns `standardise` off, so an
    exported graph holds a plain Conv instead of a training-mode BatchNormalization on the weight.
    """

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1) -> None:
        super().__init__(cin, cout, kernel, stride=stride, padding=0, bias=False)
        self.standardise = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = standardise_weight(self.weight) if self.standardise else self.weight
        x = pad_same(x, self.kernel_size[0], self.stride[0])
        return F.conv2d(x, w, None, self.stride)


class GroupNormAct(nn.GroupNorm):
    """GroupNorm(32) optionally followed by ReLU (HF BitGroupNormActivation)."""

    def __init__(self, channels: int, act: bool = True) -> None:
        super().__init__(GROUPS, channels, eps=GN_EPS)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = super().forward(x)
        return F.relu(x) if self.act else x


class BitEmbedder(nn.Module):
    """Stem: 7x7/2 std conv, GN + ReLU, 3x3/2 max-pool with SAME zero padding (safe after ReLU)."""

    def __init__(self) -> None:
        super().__init__()
        self.convolution = StdConv2dSame(3, BIT_STEM, 7, stride=2)
        self.norm = GroupNormAct(BIT_STEM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.convolution(x))
        return F.max_pool2d(pad_same(x, 3, 2), 3, 2)


class BitDownsample(nn.Module):
    """Projection shortcut of a stage's first block: strided 1x1 std conv + GN (no activation)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv = StdConv2dSame(cin, cout, 1, stride=stride)
        self.norm = GroupNormAct(cout, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(x))


class BitBottleneck(nn.Module):
    """Non-pre-activation bottleneck: 1x1, 3x3 (carries the stride), 1x1, plus shortcut, then ReLU."""

    def __init__(self, cin: int, cout: int, stride: int, first: bool) -> None:
        super().__init__()
        mid = cout // 4
        self.downsample = BitDownsample(cin, cout, stride) if first else None
        self.conv1 = StdConv2dSame(cin, mid, 1)
        self.norm1 = GroupNormAct(mid)
        self.conv2 = StdConv2dSame(mid, mid, 3, stride=stride)
        self.norm2 = GroupNormAct(mid)
        self.conv3 = StdConv2dSame(mid, cout, 1)
        self.norm3 = GroupNormAct(cout, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        x = self.norm1(self.conv1(x))
        x = self.norm2(self.conv2(x))
        x = self.norm3(self.conv3(x))
        return F.relu(x + shortcut)


class BitStage(nn.Module):
    def __init__(self, cin: int, cout: int, depth: int, stride: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            BitBottleneck(cin if i == 0 else cout, cout, stride if i == 0 else 1, first=i == 0) for i in range(depth)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return x


class BitEncoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        cins = (BIT_STEM,) + BIT_WIDTHS[:-1]
        self.stages = nn.ModuleList(
            BitStage(cin, cout, depth, 1 if s == 0 else 2)
            for s, (cin, cout, depth) in enumerate(zip(cins, BIT_WIDTHS, BIT_DEPTHS))
        )


class BitModel(nn.Module):
    """BiT-R50 stem and stages 1-3; returns every stage's map (256@96, 512@48, 1024@24 at 384 input)."""

    def __init__(self) -> None:
        super().__init__()
        self.embedder = BitEmbedder()
        self.encoder = BitEncoder()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.embedder(x)
        maps = []
        for stage in self.encoder.stages:
            x = stage(x)
            maps.append(x)
        return maps


class BitBackbone(nn.Module):
    """Holds the BiT model at `.bit`, as in the HF key layout."""

    def __init__(self) -> None:
        super().__init__()
        self.bit = BitModel()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.bit(x)


class HybridEmbeddings(nn.Module):
    """BiT stage-3 map -> 1x1 conv to 768 -> 576 row-major tokens, CLS prepended, position added.

    Also returns the BiT stage-1 and stage-2 maps, which skip the transformer to feed the neck.
    HF bilinear-resizes the 24x24 position grid to 24x24, an identity, so it is not done here.
    """

    def __init__(self) -> None:
        super().__init__()
        self.cls_token = nn.Parameter(torch.zeros(1, 1, HIDDEN))
        self.position_embeddings = nn.Parameter(torch.zeros(1, GRID * GRID + 1, HIDDEN))
        self.backbone = BitBackbone()
        self.projection = nn.Conv2d(BIT_WIDTHS[-1], HIDDEN, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        stage1, stage2, stage3 = self.backbone(x)
        tokens = self.projection(stage3).flatten(2).transpose(1, 2)
        cls = self.cls_token.expand(tokens.shape[0], -1, -1)
        return torch.cat([cls, tokens], dim=1) + self.position_embeddings, [stage1, stage2]


class Dense(nn.Module):
    """A Linear kept at `.dense`, so keys read `<name>.dense.weight` as in HF."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.dense = nn.Linear(cin, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dense(x)


class SelfAttention(nn.Module):
    """Separate q/k/v projections, 12 heads of 64, softmax(q k^T / 8) v."""

    def __init__(self) -> None:
        super().__init__()
        self.query = nn.Linear(HIDDEN, HIDDEN)
        self.key = nn.Linear(HIDDEN, HIDDEN)
        self.value = nn.Linear(HIDDEN, HIDDEN)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return multi_head_attention(self.query(x), self.key(x), self.value(x), HEADS)


class Attention(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.attention = SelfAttention()
        self.output = Dense(HIDDEN, HIDDEN)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.output(self.attention(x))


class VitLayer(nn.Module):
    """Pre-LN transformer block: x + attn(LN(x)), then x + fc2(GELU(fc1(LN(x))))."""

    def __init__(self) -> None:
        super().__init__()
        self.attention = Attention()
        self.intermediate = Dense(HIDDEN, MLP_HIDDEN)
        self.output = Dense(MLP_HIDDEN, HIDDEN)
        self.layernorm_before = nn.LayerNorm(HIDDEN, eps=LN_EPS)
        self.layernorm_after = nn.LayerNorm(HIDDEN, eps=LN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attention(self.layernorm_before(x))
        return x + self.output(F.gelu(self.intermediate(self.layernorm_after(x))))


class VitEncoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layer = nn.ModuleList(VitLayer() for _ in range(LAYERS))


class DPTViTHybrid(nn.Module):
    """`dpt.*`: embeddings and the ViT; returns [BiT stage 1, BiT stage 2, ViT block 8, ViT block 11]."""

    def __init__(self) -> None:
        super().__init__()
        self.embeddings = HybridEmbeddings()
        self.encoder = VitEncoder()
        self.layernorm = nn.LayerNorm(HIDDEN, eps=LN_EPS)  # in the checkpoint; does not reach the depth

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        tokens, features = self.embeddings(x)
        for i, layer in enumerate(self.encoder.layer):
            tokens = layer(tokens)
            if i in VIT_TAPS:
                features.append(tokens)
        return features
