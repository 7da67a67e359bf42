"""EffHandEgoNet3D: the SHARP pose network, with the authors' exact state-dict layout and behaviour.

EfficientNetV2-S trunk (B,1280,16,16) -> two independent deconvolution upsamplers giving 21 sigmoid
heatmaps per hand (128x128), and linear heads on the 2x2-max-pooled trunk for handedness logits and
per-joint depth z (mm). The authors' state dict also holds deconv3, deconv4 and deconv5.norm, which
their forward never uses; they are kept so `checkpoint_best.pth` loads with strict key matching.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import IMAGENET_MEAN, IMAGENET_STD, JOINTS_PER_HAND
from sharp_ref.checkpoints import CheckpointError, load_into, read_state_dict, sha256_file
from sharp_ref.efficientnet_v2 import HEAD_CH, efficientnet_v2_s_features, init_efficientnet
from sharp_ref.untrained import calibrate_batchnorm

UPSAMPLE_CH = 256
POOLED_FEATURES = HEAD_CH * 8 * 8  # 81920: MaxPool 2x2 on the 16x16 map, flattened C,H,W
INIT_SEED = 0


class Backbone(nn.Module):
    """Holds the trunk at `backbone.0` so keys read `backbone.backbone.0.<torchvision features key>`."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.Sequential(efficientnet_v2_s_features())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.backbone(x)


class DeconvBlock(nn.Module):
    """ConvTranspose2d k2 s2 (non-overlapping 2x upsampling) with an optional BN + ReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.deconv = nn.ConvTranspose2d(cin, cout, 2, 2, 0)
        self.norm = nn.Sequential(nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor, normalise: bool = True) -> torch.Tensor:
        x = self.deconv(x)
        return self.norm(x) if normalise else x


class HeatmapUpsampler(nn.Module):
    """16x16 trunk -> 128x128 heatmaps: deconv1 + BN + ReLU, deconv2 + BN + ReLU, deconv5 bare, 1x1, sigmoid."""

    def __init__(self, cin: int = HEAD_CH, joints: int = JOINTS_PER_HAND) -> None:
        super().__init__()
        self.deconv1 = DeconvBlock(cin, UPSAMPLE_CH)
        self.deconv2 = DeconvBlock(UPSAMPLE_CH, UPSAMPLE_CH)
        self.deconv3 = DeconvBlock(UPSAMPLE_CH, UPSAMPLE_CH)  # in the checkpoint, unused
        self.deconv4 = DeconvBlock(UPSAMPLE_CH, UPSAMPLE_CH)  # in the checkpoint, unused
        self.deconv5 = DeconvBlock(UPSAMPLE_CH, UPSAMPLE_CH)  # its norm is in the checkpoint, unused
        self.final = nn.Conv2d(UPSAMPLE_CH, joints, 1)

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        x = self.deconv2(self.deconv1(f))
        x = self.deconv5(x, normalise=False)
        return torch.sigmoid(self.final(x))


class EffHandEgoNet3D(nn.Module):
    """Returns (heatmaps (B,42,128,128), left logits (B,2), right logits (B,2), z (B,42) mm).

    Input: (B,3,512,512) ImageNet-normalised RGB. Post-processing (soft-argmax, lifting) is separate,
    in `sharp_ref.geometry`, so it can be reused with any frame size and intrinsics.
    """

    def __init__(self) -> None:
        super().__init__()
        self.backbone = Backbone()
        self.left_hand = nn.Linear(POOLED_FEATURES, 2)
        self.right_hand = nn.Linear(POOLED_FEATURES, 2)
        self.left_pose = HeatmapUpsampler()
        self.right_pose = HeatmapUpsampler()
        self.z_estimation_l = nn.Linear(POOLED_FEATURES, JOINTS_PER_HAND)
        self.z_estimation_r = nn.Linear(POOLED_FEATURES, JOINTS_PER_HAND)
        self.pool = nn.MaxPool2d(2, 2)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        f = self.backbone(x)
        flat = torch.flatten(self.pool(f), 1)
        heatmaps = torch.cat([self.left_pose(f), self.right_pose(f)], dim=1)
        z = torch.cat([self.z_estimation_l(flat), self.z_estimation_r(flat)], dim=1)
        return heatmaps, self.left_hand(flat), self.right_hand(flat), z


UNUSED_KEY_PARTS = (".deconv3.", ".deconv4.", ".deconv5.norm.")


def build_effhandegonet3d(
    weights: str | Path | None = None, backbone_weights: str | Path | None = None
) -> tuple[EffHandEgoNet3D, str]:
    """The pose net in eval mode and the sha256 of its weights ("untrained" for the seeded init).

    `weights`: the authors' checkpoint_best.pth (a flat state dict, 862 keys). `backbone_weights`: a
    torchvision EfficientNetV2-S ImageNet file for the trunk alone; the heads stay at the seeded init,
    so the result is still untrained as a pose net.
    """
    torch.manual_seed(INIT_SEED)
    model = EffHandEgoNet3D()
    init_efficientnet(model.backbone)
    tag = "untrained"
    if weights is None:
        init_untrained(model)
    if weights is not None:
        load_into(model, read_state_dict(weights), str(weights))
        tag = sha256_file(weights)
    elif backbone_weights is not None:
        load_backbone(model, backbone_weights)
    return model.eval(), tag


RESIDUAL_GAMMA = 0.1
UNTRAINED_Z_MM = 450.0  # a typical egocentric hand distance, so untrained outputs have real-world scale


def calibration_batch(n: int = 6) -> torch.Tensor:
    """Seeded, image-like normalised inputs: smooth colour fields plus texture, a blanked (masked) region."""
    g = torch.Generator().manual_seed(INIT_SEED)
    rgb = F.interpolate(torch.rand(n, 3, 8, 8, generator=g), size=(512, 512), mode="bilinear", align_corners=False)
    rgb = (rgb + torch.linspace(0.0, 0.5, n).reshape(n, 1, 1, 1) * torch.rand(n, 3, 512, 512, generator=g)).clamp(0, 1)
    field = F.interpolate(torch.rand(n, 1, 4, 4, generator=g), size=(512, 512), mode="bilinear")
    keep = field > torch.linspace(0.0, 0.9, n).reshape(n, 1, 1, 1)  # from unmasked to mostly blanked
    mean = torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1)
    return (rgb * keep - mean) / std


@torch.no_grad()
def init_untrained(model: EffHandEgoNet3D) -> None:
    """Residual branches damped (BN gamma 0.1), BN statistics from a seeded image-like batch, then heads
    rescaled on that batch so
    z is about 450 +- 20 mm and logits about +-2 on typical features.

    Only makes untrained exports numerically meaningful for parity checks; they stay untrained.
    """
    x = calibration_batch()
    for block in model.backbone.modules():
        if getattr(block, "use_res", False):  # damp residual branches: stable on any input, not only x
            block.block[-1][1].weight.fill_(RESIDUAL_GAMMA)
    calibrate_batchnorm(model, (x,))
    flat = torch.flatten(model.pool(model.backbone(x)), 1)
    rms = flat.pow(2).mean().sqrt().clamp_min(1e-12)
    g = torch.Generator().manual_seed(INIT_SEED + 1)
    for heads, mean, spread in (((model.z_estimation_l, model.z_estimation_r), UNTRAINED_Z_MM, 20.0),
                                ((model.left_hand, model.right_hand), 0.0, 2.0)):
        for head in heads:
            # sum of 81920 terms w_i f_i has std sigma * rms * sqrt(81920) = spread for typical features
            sigma = spread / (rms * head.in_features**0.5)
            head.weight.copy_(torch.randn(head.weight.shape, generator=g) * sigma)
            head.bias.fill_(mean)


def load_backbone(model: EffHandEgoNet3D, path: str | Path) -> None:
    """Load torchvision's ImageNet EfficientNetV2-S file (`features.*`, `classifier.*`) into the trunk."""
    sd = read_state_dict(path)
    features = {k[len("features."):]: v for k, v in sd.items() if k.startswith("features.")}
    if not features:
        raise CheckpointError(f"{path}: no 'features.*' keys; not a torchvision EfficientNetV2-S checkpoint")
    extra = [k for k in sd if not k.startswith(("features.", "classifier."))]
    if extra:
        raise CheckpointError(f"{path}: unexpected keys for torchvision EfficientNetV2-S: {', '.join(extra[:5])}")
    load_into(model.backbone.backbone[0], features, str(path))
