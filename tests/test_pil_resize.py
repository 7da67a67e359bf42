"""runtime.core.pil_resize against Pillow itself (a test-only oracle) and against answers worked out by hand.

Pillow 13.0 may run the vertical pass first when the height shrinks markedly more than the width; the
authors' Pillow (and this module) always run the horizontal pass first. Shapes where the versions can
differ are therefore checked against two explicit one-axis Pillow resizes (horizontal, then vertical),
which every Pillow version computes alike.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import runtime.core.pil_resize as pil_resize
from runtime.core.pil_resize import axis_weights, resize_bilinear_pil
from runtime.core.resize import preprocess_depth
from tests.pillow_oracle import pillow_horizontal_then_vertical

Image = pytest.importorskip("PIL.Image", reason="Pillow is the test oracle (dev extra)")


def random_image(h: int, w: int, seed: int, channels: int | None = 3) -> np.ndarray:
    shape = (h, w) if channels is None else (h, w, channels)
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def pillow_resize(img: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    return np.asarray(Image.fromarray(img).resize(size_wh, Image.BILINEAR))


@pytest.mark.parametrize(
    "in_wh, out_wh",
    [
        ((1280, 720), (384, 384)),  # H2O frames, the depth stage's case
        ((1920, 1080), (384, 384)),
        ((640, 480), (384, 384)),
        ((100, 50), (384, 384)),  # upscaling on both axes
        ((384, 384), (384, 384)),  # identity: a copy
        ((1279, 721), (383, 385)),  # odd sizes, one axis down and one up
        ((1280, 384), (384, 384)),  # only the width changes: horizontal pass only
        ((384, 720), (384, 384)),  # only the height changes: vertical pass only
        ((1, 1), (5, 3)),
    ],
)
def test_equals_pillow_pixel_for_pixel(in_wh, out_wh):
    img = random_image(in_wh[1], in_wh[0], seed=in_wh[0] * 7 + out_wh[1])
    ours = resize_bilinear_pil(img, out_wh)
    theirs = pillow_resize(img, out_wh)
    assert ours.dtype == np.uint8 and ours.shape == (out_wh[1], out_wh[0], 3)
    assert np.array_equal(ours, theirs), f"{int((ours != theirs).sum())} pixels differ"


@pytest.mark.parametrize(
    "in_wh, out_wh, channels",
    [
        ((720, 1280), (384, 384), 3),  # portrait: Pillow 13.0 would shrink the height first
        ((7, 3), (384, 2), 3),
        ((333, 121), (97, 200), None),  # grayscale (Pillow mode "L")
        ((50, 31), (20, 77), 3),
    ],
)
def test_equals_pillow_horizontal_then_vertical(in_wh, out_wh, channels):
    img = random_image(in_wh[1], in_wh[0], seed=sum(in_wh) + sum(out_wh), channels=channels)
    ours = resize_bilinear_pil(img, out_wh)
    assert np.array_equal(ours, pillow_horizontal_then_vertical(img, out_wh))


def test_random_shapes_equal_pillow():
    rng = np.random.default_rng(11)
    for _ in range(12):
        in_w, in_h, out_w, out_h = (int(v) for v in rng.integers(1, 400, 4))
        img = random_image(in_h, in_w, seed=int(rng.integers(1 << 30)))
        ours = resize_bilinear_pil(img, (out_w, out_h))
        assert np.array_equal(ours, pillow_horizontal_then_vertical(img, (out_w, out_h))), (in_w, in_h, out_w, out_h)


def test_hand_worked_upscale_row():
    """[0, 255] -> 4 pixels: centres 0.25, 0.75, 1.25, 1.75. The outer two see one pixel only (the window
    [round(c - 1), round(c + 1)) is clamped to the image); the inner two weigh 3/4 and 1/4:
    (255 * round(2^22 / 4) + 2^21) >> 22 = 64 and (255 * round(3 * 2^22 / 4) + 2^21) >> 22 = 191."""
    row = np.array([[0, 255]], np.uint8)
    assert resize_bilinear_pil(row, (4, 1)).tolist() == [[0, 64, 191, 255]]


def test_hand_worked_antialiased_downscale():
    """[0, 255, 0, 255] -> 2 pixels: the triangle is 2 pixels wide, centres 1.0 and 3.0. Output 0 sees
    pixels 0..2 with weights 3/7, 3/7, 1/7, output 1 sees pixels 1..3 with 1/7, 3/7, 3/7:
    (255 * 1797559 + 2^21) >> 22 = 109 and (255 * (599186 + 1797559) + 2^21) >> 22 = 146.
    (OpenCV's INTER_LINEAR averages the middle pixels instead: 128 and 128.)"""
    row = np.array([[0, 255, 0, 255]], np.uint8)
    assert resize_bilinear_pil(row, (2, 1)).tolist() == [[109, 146]]
    assert axis_weights(4, 2).taps[0, :3].tolist() == [1797559, 1797559, 599186]


def test_constant_image_stays_constant():
    img = np.full((720, 1280, 3), 173, np.uint8)
    for size in ((384, 384), (1500, 7), (1, 1)):
        out = resize_bilinear_pil(img, size)
        assert out.shape == (size[1], size[0], 3) and np.all(out == 173)


def test_fast_path_fixes_near_ties_and_matches_exact_formula(monkeypatch):
    """The float32 BLAS path must hand every near-tie to the integer formula; forcing the integer
    formula everywhere must give the same image."""
    img = random_image(200, 333, seed=5)
    calls = []
    exact = pil_resize._exact_values

    def spy(src, weights, flat):
        calls.append(flat.size)
        return exact(src, weights, flat)

    monkeypatch.setattr(pil_resize, "_exact_values", spy)
    fast = resize_bilinear_pil(img, (100, 60))
    assert calls and all(n > 0 for n in calls)  # this image has near-ties on both passes
    monkeypatch.setattr(pil_resize, "_EXACT_ONLY_MARGIN", 0.0)
    assert np.array_equal(resize_bilinear_pil(img, (100, 60)), fast)
    assert np.array_equal(fast, pillow_resize(img, (100, 60)))


def test_extreme_downscale_uses_exact_formula_and_equals_pillow():
    img = random_image(2, 9000, seed=9)
    assert axis_weights(9000, 1).margin >= pil_resize._EXACT_ONLY_MARGIN
    assert np.array_equal(resize_bilinear_pil(img, (1, 2)), pillow_resize(img, (1, 2)))


def test_views_identity_and_cache():
    img = random_image(300, 500, seed=3)
    view = img[::2, 1::2]  # non-contiguous input
    assert np.array_equal(resize_bilinear_pil(view, (64, 48)), pillow_resize(np.ascontiguousarray(view), (64, 48)))
    same = resize_bilinear_pil(img, (500, 300))
    assert np.array_equal(same, img) and not np.shares_memory(same, img)
    assert axis_weights(1280, 384) is axis_weights(1280, 384)


def test_rejects_bad_input():
    img = random_image(10, 10, seed=1)
    with pytest.raises(ValueError, match="uint8"):
        resize_bilinear_pil(img.astype(np.float32), (5, 5))
    with pytest.raises(ValueError, match="positive"):
        resize_bilinear_pil(img, (0, 5))
    with pytest.raises(ValueError, match="shape"):
        resize_bilinear_pil(img[None], (5, 5))


def test_preprocess_depth_is_pillow_over_255():
    frame = random_image(720, 1280, seed=2)
    x = preprocess_depth(frame)
    assert x.shape == (3, 384, 384) and x.dtype == np.float32
    assert 0.0 <= x.min() and x.max() <= 1.0
    expected = pillow_resize(frame, (384, 384)).transpose(2, 0, 1).astype(np.float32) / np.float32(255.0)
    assert np.array_equal(x, expected)
    assert not np.array_equal(x, preprocess_depth(frame, resample="cv2_linear"))  # the rules differ
    cv2_expected = cv2.resize(frame, (512, 512), interpolation=cv2.INTER_LINEAR).transpose(2, 0, 1) / np.float32(255)
    assert np.array_equal(preprocess_depth(frame, (512, 512), resample="cv2_linear"), cv2_expected)
    with pytest.raises(ValueError, match="resample"):
        preprocess_depth(frame, resample="bicubic")
