"""The depth stage's image preparation, torch-free, shared by the runtime and the reference pipeline.

DPT-Hybrid as SHARP ran it (Hugging Face DPTFeatureExtractor for Intel/dpt-hybrid-midas) squashes the
whole uint8 RGB frame to 384x384 (no aspect kept, no crop or pad) with PIL's BILINEAR resize, which
antialiases when shrinking, and then normalises (x/255 - 0.5)/0.5. The default here reproduces that
resize bit for bit without Pillow (`runtime.core.pil_resize`), so depth.onnx sees exactly the authors' input;
OpenCV's INTER_LINEAR samples only the 2x2 nearest pixels and gives a sharper, different image.
The normalisation lives in the graph (depth.onnx and `sharp_ref.dpt_hybrid.DepthStage` both apply
it), so this function stops at RGB in [0,1].

Depth Anything V2's reference processor resizes bicubically with antialiasing; its depth files say
"pil_bicubic" (Pillow's antialiased BICUBIC, reproduced bit for bit the same way) in their facts.
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from runtime.core.facts import DEPTH_INPUT_SIZE
from runtime.core.pil_resize import resize_bicubic_pil, resize_bilinear_pil

Resample = Literal["pil_bilinear", "pil_bicubic", "cv2_linear"]


def preprocess_depth(
    frame_rgb_uint8: np.ndarray,
    size_wh: tuple[int, int] = (DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE),
    *,
    resample: Resample = "pil_bilinear",
) -> np.ndarray:
    """(H,W,3) uint8 RGB frame -> (3,h,w) float32 RGB in [0,1] (384x384 by default), squashed.

    `size_wh` lets a runtime take the size from a model's metadata instead. `resample`: "pil_bilinear"
    (default) is the authors' depth rule, equal to PIL.Image.resize(BILINEAR) in every pixel;
    "pil_bicubic" equals PIL.Image.resize(BICUBIC) (the Depth Anything V2 backend's rule); "cv2_linear" is cv2.INTER_LINEAR, the rule of the pose input (albumentations' Resize), for callers
    that squash other inputs with this function.
    """
    frame = np.asarray(frame_rgb_uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an (H,W,3) RGB frame, got shape {frame.shape}")
    if frame.dtype != np.uint8:
        raise ValueError(f"expected a uint8 frame, got {frame.dtype}")
    resized = resize_rgb(frame, size_wh, resample)
    return np.ascontiguousarray(resized.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)


def resize_rgb(frame: np.ndarray, size_wh: tuple[int, int], resample: Resample) -> np.ndarray:
    """(H,W,3) uint8 -> (h,w,3) uint8 by one of the contract's resize rules (facts' "resample" key)."""
    size = (int(size_wh[0]), int(size_wh[1]))
    if resample == "pil_bilinear":
        return resize_bilinear_pil(frame, size)
    if resample == "pil_bicubic":
        return resize_bicubic_pil(frame, size)
    if resample == "cv2_linear":
        return cv2.resize(frame, size, interpolation=cv2.INTER_LINEAR)
    raise ValueError(f"resample must be 'pil_bilinear', 'pil_bicubic' or 'cv2_linear', got {resample!r}")
