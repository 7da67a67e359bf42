"""SHARP pseudo-depth masking: keep pixels whose depth / per-image max >= t, blank the rest.

`mask_from_depth` is the rule the pose graph runs (float map, resized bilinearly to the image). The
authors' data path (`authors_mask`) quantises to uint8 first and resizes the quantised map with OpenCV;
both give the same mask except on boundary pixels (see sharp_models.md section 1).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from runtime.core.facts import DEFAULT_THRESHOLD_U8


def mask_from_depth(depth: torch.Tensor, size: tuple[int, int], threshold: torch.Tensor) -> torch.Tensor:
    """(B,1,h,w) relative inverse depth -> (B,1,H,W) {0,1} keep-mask at `size` (H, W).

    Bilinear resize without antialias, per-image max over the resized map, keep d/max >= t. A map whose
    max is <= 0 keeps everything (masks nothing).
    """
    d = F.interpolate(depth, size=size, mode="bilinear", align_corners=False)
    dmax = d.amax(dim=(1, 2, 3), keepdim=True)
    valid = dmax > 0
    ratio = d / torch.where(valid, dmax, torch.ones_like(dmax))
    keep = (ratio >= threshold.reshape(1, 1, 1, 1)) | ~valid
    return keep.to(depth.dtype)


def quantise_depth(depth: np.ndarray) -> np.ndarray:
    """The authors' stored form: uint8(d * 255 / max(d)), truncating (their PNG cache)."""
    d = depth.astype(np.float32)
    m = float(d.max())
    if m <= 0:
        return np.zeros(d.shape, np.uint8)
    return np.clip(d * 255.0 / m, 0, 255).astype(np.uint8)


def authors_mask(depth_u8: np.ndarray, frame_hw: tuple[int, int],
                 threshold_u8: int = DEFAULT_THRESHOLD_U8) -> np.ndarray:
    """The authors' rule on the uint8 map: cv2 bilinear resize to the frame, keep q >= t (t = 0: keep all)."""
    import cv2

    q = cv2.resize(depth_u8, (frame_hw[1], frame_hw[0]), interpolation=cv2.INTER_LINEAR)
    if threshold_u8 <= 0:
        return np.ones(frame_hw, bool)
    return q >= threshold_u8


def apply_mask(frame: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Blank (set to 0) the pixels of an HxWx3 frame where `keep` is False."""
    return frame * keep[..., None].astype(frame.dtype)
