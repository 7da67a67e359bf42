"""The stage graphs as torch modules: exactly what `export/` traces, with the contract's I/O order.

Each wraps a reference network with the pre/post-processing the contract puts inside the graph, so
the ONNX file needs no torch-side code around it and the runtime only resizes frames.
"""

from __future__ import annotations

import torch
from torch import nn

from runtime.core.facts import IMAGENET_MEAN, IMAGENET_STD
from sharp_ref.action_transformer import Hand3DActionTransformer
from sharp_ref.effhandegonet3d import EffHandEgoNet3D
from sharp_ref.geometry import lift, soft_argmax, to_pixels
from sharp_ref.masking import mask_from_depth


class PoseStage(nn.Module):
    """(image, depth, K, image_size, threshold) -> (heatmaps, handedness, z, uv, xyz).

    image (B,3,512,512) RGB in [0,1] is masked by the depth rule, ImageNet-normalised, run through the
    pose net; uv comes from soft-argmax of exactly the output heatmaps scaled by (W,H), xyz from lifting
    uv with exactly the output z and K.
    """

    def __init__(self, net: EffHandEgoNet3D) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(1, 3, 1, 1), persistent=False)

    def forward(
        self, image: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, image_size: torch.Tensor,
        threshold: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        keep = mask_from_depth(depth, (image.shape[-2], image.shape[-1]), threshold)
        x = (image * keep - self.mean) / self.std
        heatmaps, left, right, z = self.net(x)
        handedness = torch.stack([left, right], dim=1)
        uv = to_pixels(soft_argmax(heatmaps), image_size)
        xyz = lift(uv, z, K)
        return heatmaps, handedness, z, uv, xyz


class ActionStage(nn.Module):
    """(frames (B,20,135)) -> (logits (B,36),)."""

    def __init__(self, net: Hand3DActionTransformer) -> None:
        super().__init__()
        self.net = net

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.net(frames),)


class FrameStage(nn.Module):
    """Fused per-frame graph: (image_depth, image, K, image_size, threshold) -> pose outputs + depth.

    The depth net's map goes straight into the pose stage's mask, so a GPU runs the whole per-frame
    path without a host round trip. Same numbers as depth.onnx followed by pose.onnx.
    """

    def __init__(self, depth: nn.Module, pose: PoseStage) -> None:
        super().__init__()
        self.depth = depth
        self.pose = pose

    def forward(
        self, image_depth: torch.Tensor, image: torch.Tensor, K: torch.Tensor, image_size: torch.Tensor,
        threshold: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        depth = self.depth(image_depth)
        return (*self.pose(image, depth[:, None], K, image_size, threshold), depth)
