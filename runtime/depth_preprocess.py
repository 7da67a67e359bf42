"""The depth stage's image preparation, torch-free, shared by the runtime and the reference pipeline.

DPT-Hybrid as SHARP ran it squashes the whole frame to 384x384 (no aspect kept, no crop or pad) with a
bilinear filter and normalises (x/255 - 0.5)/0.5. The normalisation lives in the graph (depth.onnx and
`sharp_ref.dpt_hybrid.DepthStage` both apply it), so this function stops at RGB in [0,1].
"""

from __future__ import annotations

import cv2
import numpy as np

from runtime.facts import DEPTH_INPUT_SIZE


def preprocess_depth(
    frame_rgb_uint8: np.ndarray, size_wh: tuple[int, int] = (DEPTH_INPUT_SIZE, DEPTH_INPUT_SIZE)
) -> np.ndarray:
    """(H,W,3) uint8 RGB frame -> (3,h,w) float32 RGB in [0,1] (384x384 by default), squashed with
    cv2.INTER_LINEAR. `size_wh` lets a runtime take the size from a model's metadata instead.

    Note: the authors' Hugging Face path resized with PIL BILINEAR, which antialiases when shrinking;
    cv2.INTER_LINEAR does not, so a large frame gives slightly sharper (not identical) input.
    """
    frame = np.asarray(frame_rgb_uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an (H,W,3) RGB frame, got shape {frame.shape}")
    if frame.dtype != np.uint8:
        raise ValueError(f"expected a uint8 frame, got {frame.dtype}")
    resized = cv2.resize(frame, (int(size_wh[0]), int(size_wh[1])), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(resized.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)
