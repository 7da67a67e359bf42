"""Deterministic sample inputs for tracing and for the post-export parity check."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from runtime.core.facts import (
    CLIP_LENGTH,
    DEFAULT_THRESHOLD,
    DEPTH_INPUT_SIZE,
    FRAME_VECTOR_LAYOUT,
    FRAME_VECTOR_LENGTH,
    H2O_INTRINSICS,
    H2O_OBJECTS,
    POSE_INPUT_SIZE,
)


def pose_inputs(batch: int = 2, depth_hw: tuple[int, int] = (DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE),
                seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Image, a depth map with a near blob (so the mask is neither empty nor full), H2O K, size, threshold."""
    g = torch.Generator().manual_seed(seed)
    size = (POSE_INPUT_SIZE, POSE_INPUT_SIZE)
    smooth = F.interpolate(torch.rand(batch, 3, 8, 8, generator=g), size=size, mode="bilinear", align_corners=False)
    image = (smooth + 0.2 * torch.rand(batch, 3, *size, generator=g)).clamp(0, 1)  # image-like, not white noise
    h, w = depth_hw
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
    blob = torch.exp(-((xx - 0.2) ** 2 + (yy - 0.3) ** 2) / 0.3)
    depth = (blob[None, None] * torch.linspace(1.0, 300.0, batch).reshape(batch, 1, 1, 1)
             + torch.rand(batch, 1, h, w, generator=g))
    i = H2O_INTRINSICS
    K = torch.tensor([[i["fx"], 0.0, i["cx"]], [0.0, i["fy"], i["cy"]], [0.0, 0.0, 1.0]]).repeat(batch, 1, 1)
    size = torch.tensor([[float(i["width"]), float(i["height"])]]).repeat(batch, 1)
    return image, depth, K, size, torch.tensor([DEFAULT_THRESHOLD])


def action_inputs(batch: int = 2, seed: int = 0) -> tuple[torch.Tensor]:
    """Frame vectors in the value ranges real ones have (u/W, v/H in [0,1], z in m, label 1..8)."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(batch, CLIP_LENGTH, FRAME_VECTOR_LENGTH, generator=g)
    hands_end, label = FRAME_VECTOR_LAYOUT["right_hand"][1], FRAME_VECTOR_LAYOUT["object_label"][0]
    frames[:, :, 2:hands_end:3] *= 0.6  # z in metres
    frames[:, :, label] = torch.randint(1, len(H2O_OBJECTS), (batch, 1), generator=g).float()
    return (frames,)
