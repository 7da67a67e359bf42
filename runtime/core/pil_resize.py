"""Pillow's BILINEAR (and BICUBIC) resize of uint8 images, reproduced bit for bit in numpy (no Pillow at run time).

Why: DPT-Hybrid as SHARP ran it (Hugging Face DPTFeatureExtractor) squashed each frame with
`PIL.Image.resize(..., BILINEAR)`, which is not OpenCV's bilinear: when shrinking, Pillow widens the
triangle filter by the scale factor (antialiasing). To feed depth.onnx exactly what the authors fed
their network, the runtime repeats Pillow's arithmetic:

- per axis, output pixel i is centred at (i + 0.5) * in/out; the filter is the triangle 1 - |t| with t
  measured in source pixels divided by max(in/out, 1) and support max(in/out, 1); the window is
  [round(c - support), round(c + support)) clamped to the image; the weights are normalised to sum 1
  and then stored as integers with PRECISION_BITS = 22 fractional bits (round half away from zero);
- a pixel is (2^21 + sum(value * weight)) >> 22, clipped to 0..255;
- the horizontal pass runs first and its uint8 result feeds the vertical pass; an axis whose size does
  not change is not resampled; the same size on both axes is a copy.

BICUBIC (the Depth Anything V2 backend's rule, `resize_bicubic_pil`) is the same arithmetic with
Pillow's cubic filter (a = -0.5, support 2 source pixels, widened when shrinking); its negative lobes
can take a sum below 0 or above 255, which the clip handles as Pillow's does.

That is the order of every Pillow the authors could have used (checked against 10.4 and 12.0 for all
shapes). Pillow 13.0 (python-pillow/Pillow#9549) runs the vertical pass first when the height shrinks
markedly more than the width (a portrait 720x1280 frame to 384x384, say), which changes some pixels by
one level; this module keeps the horizontal-first order.

How it stays fast: each pass is a few float32 matrix products (OpenCV's gemm) with banded blocks of
the weight matrix, on the image transposed so that every pass resamples rows. float32 cannot hold the
30-bit integer sums, so the products are approximations with a proven error bound
(`AxisWeights.margin`); every pixel whose value lies within that bound of a rounding boundary is
recomputed exactly in int64, so the result equals the fixed-point one in every pixel. (Integer matmuls
would be exact but numpy runs them without BLAS, about 10x slower than Pillow.)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

PRECISION_BITS = 22  # Pillow's fixed point for 8-bit images: 32 - 8 bits of value - 2 bits of headroom
_ONE = 1 << PRECISION_BITS
_HALF = 1 << (PRECISION_BITS - 1)
_BLOCK_OUTPUTS = 16  # output pixels per BLAS block: small enough that the band is mostly non-zero
_MARGIN_UNIT = 2.0**-16  # bound on float32 error per summed term: 2^-24 (unit roundoff) * 256 (max value)
_EXACT_ONLY_MARGIN = 0.125  # past this (a band thousands of pixels wide) the float path flags too much
_EXACT_CHUNK = 1 << 20  # taps gathered at once by the exact formula


@dataclass(frozen=True)
class AxisWeights:
    """Pillow's fixed-point weights for resampling one axis from `in_size` to `out_size` pixels.

    `index[i, j]` / `taps[i, j]`: source pixel and integer weight of tap j of output i (taps past the
    window have weight 0 and a clamped index). `blocks`: (src_start, src_stop, out_start, out_stop,
    the integer weights / 2^22 as a float32 (out_stop - out_start, src_stop - src_start) band).
    `margin`: a strict bound on the float32 error of one output value, in output levels.
    """

    in_size: int
    out_size: int
    index: np.ndarray
    taps: np.ndarray
    blocks: tuple[tuple[int, int, int, int, np.ndarray], ...]
    margin: float


def _triangle(t: np.ndarray) -> np.ndarray:
    """Pillow's bilinear_filter of |t|."""
    return np.where(t < 1.0, 1.0 - t, 0.0)


def _cubic(t: np.ndarray) -> np.ndarray:
    """Pillow's bicubic_filter of |t| (a = -0.5), in its C expression order."""
    a = -0.5
    near = ((a + 2.0) * t - (a + 3.0)) * t * t + 1
    far = (((t - 5) * t + 8) * t - 4) * a
    return np.where(t < 1.0, near, np.where(t < 2.0, far, 0.0))


# filter name -> (support in source pixels before widening, filter of |t|)
FILTERS = {"bilinear": (1.0, _triangle), "bicubic": (2.0, _cubic)}


@lru_cache(maxsize=32)
def axis_weights(in_size: int, out_size: int, kind: str = "bilinear") -> AxisWeights:
    """Pillow's precompute_coeffs + normalize_coeffs_8bpc for the BILINEAR (or BICUBIC) filter and the
    full box [0, in_size), in the same float64 operations and order (so the integer weights come out equal)."""
    if in_size < 1 or out_size < 1:
        raise ValueError(f"sizes must be positive, got {in_size} -> {out_size}")
    if kind not in FILTERS:
        raise ValueError(f"unknown filter {kind!r}; choose from {', '.join(FILTERS)}")
    base_support, kernel = FILTERS[kind]
    scale = in_size / out_size
    filter_scale = max(scale, 1.0)
    support = base_support * filter_scale  # in source pixels, widened when shrinking
    ksize = int(np.ceil(support)) * 2 + 1
    center = (np.arange(out_size) + 0.5) * scale
    # C's (int) cast truncates toward zero; the results are clamped to the image right after
    first = np.maximum(np.trunc(center - support + 0.5).astype(np.int64), 0)
    stop = np.minimum(np.trunc(center + support + 0.5).astype(np.int64), in_size)
    tap = np.arange(ksize)
    inside = tap[None, :] < (stop - first)[:, None]
    t = ((first[:, None] + tap[None, :]).astype(np.float64) - center[:, None] + 0.5) * (1.0 / filter_scale)
    t = np.abs(t)
    w = np.where(inside, kernel(t), 0.0)
    total = np.zeros(out_size)
    for j in range(ksize):  # left to right like the C loop: a pairwise sum could round differently
        total = total + w[:, j]
    w = w / np.where(total == 0.0, 1.0, total)[:, None]
    taps = np.trunc(np.where(w < 0.0, w * _ONE - 0.5, w * _ONE + 0.5)).astype(np.int64)
    index = np.minimum(first[:, None] + tap[None, :], in_size - 1)

    blocks = []
    for o0 in range(0, out_size, _BLOCK_OUTPUTS):
        o1 = min(o0 + _BLOCK_OUTPUTS, out_size)
        a, b = int(first[o0:o1].min()), int(stop[o0:o1].max())
        dense = np.zeros((o1 - o0, b - a), np.float64)
        rows = np.repeat(np.arange(o1 - o0), ksize)
        cols = (first[o0:o1, None] + tap[None, :] - a).ravel()
        keep = inside[o0:o1].ravel()
        dense[rows[keep], cols[keep]] = taps[o0:o1].ravel()[keep]
        blocks.append((a, b, o0, o1, (dense / _ONE).astype(np.float32)))  # k / 2^22 is exact in float32
    # Error bound of a float32 dot product in any summation order: n * 2^-24 * sum|x * w| <= n * 2^-16 * s
    # (x <= 255, s = max(1, sum|w|): bicubic's negative lobes make sum|w| exceed 1), with n the
    # non-zero terms (products and sums with an exact 0 are exact). Adding +-margin rounds once more
    # (<= 2^-15 below 512): (n + 4) * s units cover both, strictly.
    abs_sum = float(np.abs(taps).sum(axis=1).max()) / _ONE
    margin = (int(inside.sum(axis=1).max()) + 4) * _MARGIN_UNIT * max(1.0, abs_sum)
    return AxisWeights(in_size, out_size, index, taps, tuple(blocks), margin)


def _exact_values(src: np.ndarray, weights: AxisWeights, flat: np.ndarray) -> np.ndarray:
    """Pillow's integer formula for the outputs at `flat` (indices into the (out_size, m) result), in
    chunks so that a huge band (an extreme downscale) cannot take much memory."""
    m = src.shape[1]
    values = np.empty(flat.size, np.uint8)
    step = max(1, _EXACT_CHUNK // weights.taps.shape[1])
    for start in range(0, flat.size, step):
        rows, cols = np.divmod(flat[start:start + step], m)
        acc = (src[weights.index[rows], cols[:, None]] * weights.taps[rows]).sum(axis=1)
        values[start:start + step] = np.clip((acc + _HALF) >> PRECISION_BITS, 0, 255)
    return values


def resample_rows(src: np.ndarray, weights: AxisWeights) -> np.ndarray:
    """(in_size, m) uint8 -> (out_size, m) uint8: resample along axis 0, every column alike."""
    if src.shape[0] != weights.in_size:
        raise ValueError(f"expected {weights.in_size} rows, got {src.shape[0]}")
    m = src.shape[1]
    if weights.margin >= _EXACT_ONLY_MARGIN:
        return _exact_values(src, weights, np.arange(weights.out_size * m)).reshape(weights.out_size, m)
    x = src.astype(np.float32)
    y = np.empty((weights.out_size, m), np.float32)
    for a, b, o0, o1, block in weights.blocks:
        # OpenCV's gemm, not numpy's: OpenBLAS threads that spin after each call slow a busy machine
        cv2.gemm(block, x[a:b], 1.0, None, 0.0, dst=y[o0:o1])
    # Pillow clips a negative sum (bicubic overshoot) to 0; OpenCV's cast below takes |value|, so clamp
    # first: a y < 0 then rounds to 0 from both sides, right since the true value is < margin < 0.5.
    np.maximum(y, 0.0, out=y)
    # Round y - margin and y + margin to the nearest level (OpenCV's saturating cast, one pass each).
    # Where both agree, no rounding boundary lies within the error bound of y, so that level is Pillow's
    # floor(value + 0.5), clipped; elsewhere (near-ties, well under 1% of pixels) the exact formula decides.
    low = cv2.convertScaleAbs(y, alpha=1.0, beta=-weights.margin)
    out = cv2.convertScaleAbs(y, alpha=1.0, beta=weights.margin)
    flagged = np.flatnonzero(low != out)
    if flagged.size:
        out.reshape(-1)[flagged] = _exact_values(src, weights, flagged)
    return out


def _swap_hw(img: np.ndarray) -> np.ndarray:
    """(H, W[, C]) -> contiguous (W, H[, C]); OpenCV's transpose is much faster than numpy's copy."""
    if img.ndim == 2 or img.shape[2] <= 4:
        return cv2.transpose(np.ascontiguousarray(img)).reshape((img.shape[1], img.shape[0]) + img.shape[2:])
    return np.ascontiguousarray(img.swapaxes(0, 1))


def resize_bilinear_pil(img_uint8_hwc: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """(H, W[, C]) uint8 -> (h, w[, C]) uint8, equal in every pixel to
    `PIL.Image.fromarray(img).resize((w, h), PIL.Image.BILINEAR)` with the horizontal pass first (all
    Pillow releases before 13.0; Pillow 13.0 agrees too unless the height shrinks markedly more)."""
    return resize_pil(img_uint8_hwc, size_wh, "bilinear")


def resize_bicubic_pil(img_uint8_hwc: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """As `resize_bilinear_pil`, equal in every pixel to Pillow's `resize((w, h), PIL.Image.BICUBIC)`."""
    return resize_pil(img_uint8_hwc, size_wh, "bicubic")


def resize_pil(img_uint8_hwc: np.ndarray, size_wh: tuple[int, int], kind: str) -> np.ndarray:
    """Pillow's two-pass resize with filter `kind` ("bilinear" or "bicubic"), horizontal pass first."""
    img = np.asarray(img_uint8_hwc)
    if img.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {img.dtype}")
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {img.shape}")
    w, h = (int(v) for v in size_wh)
    if w < 1 or h < 1:
        raise ValueError(f"output size must be positive, got {size_wh}")
    in_h, in_w = img.shape[:2]
    channels = img.shape[2:]
    out = np.ascontiguousarray(img)
    if w != in_w:  # horizontal pass first, on the transposed image so that it resamples rows
        cols = resample_rows(_swap_hw(out).reshape(in_w, -1), axis_weights(in_w, w, kind))
        out = _swap_hw(cols.reshape((w, in_h) + channels))
    if h != in_h:
        out = resample_rows(out.reshape(in_h, -1), axis_weights(in_h, h, kind)).reshape((h, w) + channels)
    return out.copy() if out is img else out
