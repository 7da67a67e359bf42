"""Depth Anything V2 Small, a second depth backend, in plain torch with the Hugging Face state-dict layout.

`depth-anything/Depth-Anything-V2-Small-hf` (`DepthAnythingForDepthEstimation`) loads key for key (see
`sharp_ref.depth_anything_loading`) without transformers. Structure, for an input of 14g x 14g pixels:

  DINOv2-S/14: 14x14/14 patch conv -> g*g tokens + CLS + position embeddings (stored for 37x37 = 518 px,
  resized bicubically for other grids) -> 12 pre-LN blocks with LayerScale (hidden 384, 6 heads, MLP 1536)
  hidden states after blocks 3, 6, 9, 12 -> final LayerNorm -> CLS dropped -> (384, g, g) maps
  reassemble: 1x1 conv to 48/96/192/384, then x4 / x2 transposed conv, identity, 3x3/2 conv
  neck 3x3 convs to 64 -> fusion (deepest first, each resized to the next map) -> head -> (B, 14g, 14g)

The output is relative inverse depth (larger = nearer), like MiDaS: affine-invariant, not metric.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import DEPTH_ANYTHING_MEAN, DEPTH_ANYTHING_STD
from sharp_ref.attention import multi_head_attention
from sharp_ref.dpt_neck import ResidualConvUnit

# Architecture values of the Depth-Anything-V2-Small-hf config (see the project's depth_anything notes).
PATCH = 14
PRETRAINED_GRID = 37  # position embeddings are stored for 518 / 14 = 37 patches a side
HIDDEN = 384
LAYERS = 12
HEADS = 6
MLP_HIDDEN = 4 * HIDDEN
LN_EPS = 1e-6
OUT_INDICES = (3, 6, 9, 12)  # HF hidden_states indices: 0 is the embeddings, k the output of block k
NECK_WIDTHS = (48, 96, 192, 384)
REASSEMBLE_FACTORS = (4, 2, 1, 0.5)
FUSION = 64
HEAD_HIDDEN = 32
MAX_DEPTH = 1.0  # the relative head's ReLU output is multiplied by config.max_depth, 1 for this model
INIT_SEED = 0
INIT_STD = 0.02


def resize_position_grid(patch_pos: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """(1, G*G, C) position embeddings of a square G x G grid -> (1, h*w, C) for an h x w grid.

    As transformers' Dinov2 does it: bicubic (a = -0.75), align_corners=False, no antialias, to an
    explicit output size, computed in float32 whatever the model's dtype.
    """
    n, dim = patch_pos.shape[1], patch_pos.shape[2]
    side = math.isqrt(n)
    if side * side != n:
        raise ValueError(f"{n} position embeddings are not a square grid")
    grid = patch_pos.reshape(1, side, side, dim).permute(0, 3, 1, 2)
    resized = F.interpolate(grid.to(torch.float32), size=grid_hw, mode="bicubic", align_corners=False)
    return resized.to(patch_pos.dtype).permute(0, 2, 3, 1).reshape(1, grid_hw[0] * grid_hw[1], dim)


class PatchEmbeddings(nn.Module):
    """14x14 stride-14 conv; tokens in row-major patch order."""

    def __init__(self) -> None:
        super().__init__()
        self.projection = nn.Conv2d(3, HIDDEN, PATCH, stride=PATCH)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.projection(x).flatten(2).transpose(1, 2)


class Embeddings(nn.Module):
    """CLS + patch tokens + position embeddings (resized to the input's grid unless it is 37 x 37).

    `mask_token` is in the checkpoint for DINOv2's masked pre-training; depth estimation never uses it.
    `fix_grid` stores the resized table for one grid, so an exported graph holds a constant instead of
    a bicubic Resize on a constant (whose rounding would be the runtime's, not torch's).
    """

    def __init__(self) -> None:
        super().__init__()
        self.cls_token = nn.Parameter(torch.zeros(1, 1, HIDDEN))
        self.mask_token = nn.Parameter(torch.zeros(1, HIDDEN))
        self.position_embeddings = nn.Parameter(torch.zeros(1, PRETRAINED_GRID * PRETRAINED_GRID + 1, HIDDEN))
        self.patch_embeddings = PatchEmbeddings()
        self.fixed_grid: tuple[int, int] | None = None
        self.register_buffer("fixed_position_embeddings", torch.empty(0), persistent=False)

    def position_table(self, grid_hw: tuple[int, int]) -> torch.Tensor:
        """(1, 1 + h*w, C): the CLS position, then the patch positions for an h x w grid."""
        if self.fixed_grid == grid_hw:
            return self.fixed_position_embeddings
        if grid_hw == (PRETRAINED_GRID, PRETRAINED_GRID):
            return self.position_embeddings
        cls_pos, patch_pos = self.position_embeddings[:, :1], self.position_embeddings[:, 1:]
        return torch.cat([cls_pos, resize_position_grid(patch_pos, grid_hw)], dim=1)

    @torch.no_grad()
    def fix_grid(self, grid_hw: tuple[int, int]) -> None:
        self.fixed_grid = None
        self.fixed_position_embeddings = self.position_table(grid_hw).detach().clone()
        self.fixed_grid = grid_hw

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        grid = (int(x.shape[-2]) // PATCH, int(x.shape[-1]) // PATCH)
        tokens = self.patch_embeddings(x)
        cls = self.cls_token.expand(tokens.shape[0], -1, -1)
        return torch.cat([cls, tokens], dim=1) + self.position_table(grid)


class Attention(nn.Module):
    """Separate q/k/v/o projections, 6 heads of 64, softmax(q k^T / 8) v."""

    def __init__(self) -> None:
        super().__init__()
        self.q_proj = nn.Linear(HIDDEN, HIDDEN)
        self.k_proj = nn.Linear(HIDDEN, HIDDEN)
        self.v_proj = nn.Linear(HIDDEN, HIDDEN)
        self.o_proj = nn.Linear(HIDDEN, HIDDEN)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.o_proj(multi_head_attention(self.q_proj(x), self.k_proj(x), self.v_proj(x), HEADS))


class LayerScale(nn.Module):
    """Per-channel residual-branch scale (`lambda1`)."""

    def __init__(self) -> None:
        super().__init__()
        self.lambda1 = nn.Parameter(torch.ones(HIDDEN))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.lambda1


class Mlp(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc1 = nn.Linear(HIDDEN, MLP_HIDDEN)
        self.fc2 = nn.Linear(MLP_HIDDEN, HIDDEN)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Layer(nn.Module):
    """x + ls1(attn(LN1(x))), then x + ls2(mlp(LN2(x))) (DINOv2 block, no drop path at inference)."""

    def __init__(self) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(HIDDEN, eps=LN_EPS)
        self.attention = Attention()
        self.layer_scale1 = LayerScale()
        self.norm2 = nn.LayerNorm(HIDDEN, eps=LN_EPS)
        self.mlp = Mlp()
        self.layer_scale2 = LayerScale()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.layer_scale1(self.attention(self.norm1(x)))
        return x + self.layer_scale2(self.mlp(self.norm2(x)))


class Encoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layer = nn.ModuleList(Layer() for _ in range(LAYERS))


class Dinov2Backbone(nn.Module):
    """`backbone.*`: the hidden states at OUT_INDICES, each through the final LayerNorm, CLS kept."""

    def __init__(self) -> None:
        super().__init__()
        self.embeddings = Embeddings()
        self.encoder = Encoder()
        self.layernorm = nn.LayerNorm(HIDDEN, eps=LN_EPS)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        tokens = self.embeddings(x)
        features = []
        for index, layer in enumerate(self.encoder.layer, start=1):
            tokens = layer(tokens)
            if index in OUT_INDICES:
                features.append(self.layernorm(tokens))
        return features


def resize_layer(channels: int, factor: float) -> nn.Module:
    """Up by an integer factor with a non-overlapping transposed conv, identity at 1, down with a 3x3/2."""
    if factor > 1:
        return nn.ConvTranspose2d(channels, channels, int(factor), stride=int(factor))
    if factor == 1:
        return nn.Identity()
    return nn.Conv2d(channels, channels, 3, stride=round(1 / factor), padding=1)


class ReassembleLayer(nn.Module):
    def __init__(self, channels: int, factor: float) -> None:
        super().__init__()
        self.projection = nn.Conv2d(HIDDEN, channels, 1)
        self.resize = resize_layer(channels, factor)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.resize(self.projection(x))


class ReassembleStage(nn.Module):
    """Tokens (B, 1 + g*g, 384) -> CLS dropped -> (B, 384, g, g) -> per-stage projection and resize."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList(ReassembleLayer(c, f) for c, f in zip(NECK_WIDTHS, REASSEMBLE_FACTORS))

    def forward(self, features: list[torch.Tensor], grid_hw: tuple[int, int]) -> list[torch.Tensor]:
        maps = [t[:, 1:].transpose(1, 2).unflatten(2, grid_hw) for t in features]
        return [layer(m) for layer, m in zip(self.layers, maps)]


class FusionLayer(nn.Module):
    """1x1(resize(RCU2(x + RCU1(skip)))): bilinear align_corners=True to the next map's size, or 2x for
    the last layer. The deepest layer has no skip and never uses its RCU1 (still in the checkpoint)."""

    def __init__(self) -> None:
        super().__init__()
        self.projection = nn.Conv2d(FUSION, FUSION, 1)
        self.residual_layer1 = ResidualConvUnit(FUSION)
        self.residual_layer2 = ResidualConvUnit(FUSION)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None, size: tuple[int, int] | None) -> torch.Tensor:
        if skip is not None:
            if skip.shape[-2:] != x.shape[-2:]:  # never at square multiples of 14; kept for equal arithmetic
                skip = F.interpolate(skip, size=(int(x.shape[-2]), int(x.shape[-1])), mode="bilinear",
                                     align_corners=False)
            x = x + self.residual_layer1(skip)
        x = self.residual_layer2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.projection(x)


class FusionStage(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.ModuleList(FusionLayer() for _ in NECK_WIDTHS)

    def forward(self, maps: list[torch.Tensor]) -> torch.Tensor:
        deepest_first = maps[::-1]
        x = None
        for i, (layer, m) in enumerate(zip(self.layers, deepest_first)):
            nxt = deepest_first[i + 1] if i + 1 < len(deepest_first) else None
            size = (int(nxt.shape[-2]), int(nxt.shape[-1])) if nxt is not None else None
            x = layer(m, None, size) if x is None else layer(x, m, size)
        return x


class Neck(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.reassemble_stage = ReassembleStage()
        self.convs = nn.ModuleList(nn.Conv2d(c, FUSION, 3, padding=1, bias=False) for c in NECK_WIDTHS)
        self.fusion_stage = FusionStage()

    def forward(self, features: list[torch.Tensor], grid_hw: tuple[int, int]) -> torch.Tensor:
        maps = self.reassemble_stage(features, grid_hw)
        return self.fusion_stage([conv(m) for conv, m in zip(self.convs, maps)])


class DepthHead(nn.Module):
    """3x3 64->32, bilinear (align_corners=True) to the input size, 3x3 32->32, ReLU, 1x1 32->1, ReLU."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(FUSION, FUSION // 2, 3, padding=1)
        self.conv2 = nn.Conv2d(FUSION // 2, HEAD_HIDDEN, 3, padding=1)
        self.conv3 = nn.Conv2d(HEAD_HIDDEN, 1, 1)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        x = F.interpolate(self.conv1(x), size=size, mode="bilinear", align_corners=True)
        x = self.conv3(F.relu(self.conv2(x)))
        return (F.relu(x) * MAX_DEPTH).squeeze(1)


class DepthAnythingV2(nn.Module):
    """Depth Anything V2 Small (HF `DepthAnythingForDepthEstimation` layout): (B,3,H,W) ImageNet-normalised,
    H and W multiples of 14 -> (B,H,W) relative inverse depth. `DepthAnythingStage` takes RGB in [0,1]."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = Dinov2Backbone()
        self.neck = Neck()
        self.head = DepthHead()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = int(x.shape[-2]), int(x.shape[-1])
        if x.ndim != 4 or x.shape[1] != 3 or h % PATCH or w % PATCH or h < PATCH or w < PATCH:
            raise ValueError(f"Depth Anything V2 takes (B,3,H,W) with H and W multiples of {PATCH}, "
                             f"got {tuple(x.shape)}")
        grid = (h // PATCH, w // PATCH)
        return self.head(self.neck(self.backbone(x), grid), (grid[0] * PATCH, grid[1] * PATCH))


class DepthAnythingStage(nn.Module):
    """RGB in [0,1] (B,3,H,W) -> relative inverse depth (B,H,W); applies ImageNet (x - mean) / std itself."""

    def __init__(self, model: DepthAnythingV2) -> None:
        super().__init__()
        self.model = model
        self.register_buffer("mean", torch.tensor(DEPTH_ANYTHING_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(DEPTH_ANYTHING_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.model((image - self.mean) / self.std)


def fix_input_size(model: DepthAnythingV2, size: int) -> None:
    """Precompute the position embeddings for a size x size input (on the copy that is exported)."""
    if size % PATCH or size < PATCH:
        raise ValueError(f"the input size must be a positive multiple of {PATCH}, got {size}")
    model.backbone.embeddings.fix_grid((size // PATCH, size // PATCH))


def init_depth_anything_v2(model: DepthAnythingV2, seed: int = INIT_SEED) -> None:
    """Deterministic stand-in for real weights, chosen so an untrained depth map has real spread.

    Transformer weights, CLS and position embeddings N(0, 0.02) (HF's initializer range), LayerScale 1
    (the config's layerscale_value), norm scales 1, biases 0, mask token 0; the neck and head convs
    LeCun-normal N(0, 1/fan_in) so the signal neither dies nor explodes on its way to the head (a
    stride = kernel transposed conv's fan-in is its input channels). The head's last conv is centred (its
    weights sum to 0, so the positive ReLU features add no random offset) and its bias is 1, so the final
    ReLU clamps few pixels: the untrained map is then roughly 0..3 around 1.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            owner = model.get_submodule(name.rsplit(".", 1)[0])
            if name.endswith(("bias", "mask_token")):
                p.zero_()
            elif p.ndim == 1:  # LayerNorm scales and LayerScale lambdas
                p.fill_(1.0)
            elif isinstance(owner, nn.ConvTranspose2d):  # weight (in, out, k, k), stride = kernel
                p.copy_(torch.randn(p.shape, generator=g) * math.sqrt(1.0 / p.shape[0]))
            elif name.startswith(("neck.", "head.")):
                p.copy_(torch.randn(p.shape, generator=g) * math.sqrt(1.0 / p[0].numel()))
            else:
                p.copy_(torch.randn(p.shape, generator=g) * INIT_STD)
        model.head.conv3.weight.sub_(model.head.conv3.weight.mean())  # no constant offset from ReLU means
        model.head.conv3.bias.fill_(1.0)


def build_depth_anything_v2(weights: str | Path | None = None) -> tuple[DepthAnythingV2, str]:
    """Depth Anything V2 Small in eval mode and the sha256 of its weights ("untrained" for the seeded init).

    `weights`: a Hugging Face model folder (config.json + model.safetensors or pytorch_model.bin, sharded
    forms, a hub-cache root with one snapshot) or a single weights file in the HF layout; see
    `sharp_ref.depth_anything_loading`.
    """
    model = DepthAnythingV2()
    if weights is None:
        init_depth_anything_v2(model)
        return model.eval(), "untrained"
    from sharp_ref.depth_anything_loading import load_depth_anything_weights

    tag = load_depth_anything_weights(model, weights)  # strict: every parameter comes from the file
    return model.eval(), tag
