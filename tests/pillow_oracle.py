"""Pillow as a test oracle for runtime.core.pil_resize: its two one-axis passes made explicit.

Every Pillow version computes a one-axis resize alike, while a two-axis `resize` may run the vertical pass
first in newer releases; the authors' Pillow (and our port) always run the horizontal pass first.
"""

from __future__ import annotations

import numpy as np
import pytest


def pillow_horizontal_then_vertical(img: np.ndarray, size_wh: tuple[int, int], method: str = "BILINEAR") -> np.ndarray:
    """`img` resized by Pillow's `method` ("BILINEAR", "BICUBIC"), one axis per call, horizontal first."""
    Image = pytest.importorskip("PIL.Image", reason="Pillow is the test oracle (dev extra)")
    resample = getattr(Image, method)
    w, h = size_wh
    im = Image.fromarray(img)
    if w != im.width:
        im = im.resize((w, im.height), resample)
    if h != im.height:
        im = im.resize((w, h), resample)
    return np.asarray(im)
