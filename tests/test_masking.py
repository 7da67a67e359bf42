"""The SHARP mask rule: d / max >= t keeps a pixel; max <= 0 masks nothing; equal to the authors' uint8 rule."""

import numpy as np
import torch

from sharp_ref.masking import apply_mask, authors_mask, mask_from_depth, quantise_depth

T = torch.tensor([120 / 255])


def test_keep_rule_on_same_size_map():
    d = torch.tensor([[[[0.0, 10.0], [4.7, 4.71]]]])  # max 10: ratios 0, 1, 0.47, 0.471 vs t = 0.470588
    keep = mask_from_depth(d, (2, 2), T)
    assert keep[0, 0].tolist() == [[0.0, 1.0], [0.0, 1.0]]


def test_zero_or_negative_max_masks_nothing():
    for value in (0.0, -3.0):
        keep = mask_from_depth(torch.full((1, 1, 6, 6), value), (4, 4), T)
        assert keep.min().item() == 1.0


def test_each_image_uses_its_own_max():
    d = torch.stack([torch.tensor([[[1.0, 2.0]]]), torch.tensor([[[100.0, 20.0]]])])
    keep = mask_from_depth(d, (1, 2), torch.tensor([0.6]))
    assert keep[:, 0, 0].tolist() == [[0.0, 1.0], [1.0, 0.0]]


def test_threshold_zero_keeps_everything_nonnegative():
    d = torch.rand(1, 1, 8, 8)
    assert mask_from_depth(d, (8, 8), torch.tensor([0.0])).min().item() == 1.0


def test_resize_is_bilinear_half_pixel_like_opencv():
    import cv2

    d = np.random.default_rng(0).random((1, 1, 24, 40)).astype(np.float32) * 5
    t = 0.5
    keep = mask_from_depth(torch.from_numpy(d), (48, 80), torch.tensor([t]))[0, 0].numpy()
    up = cv2.resize(d[0, 0], (80, 48), interpolation=cv2.INTER_LINEAR)
    want = up / up.max() >= t
    assert (keep.astype(bool) != want).mean() < 0.002  # only float ties at the threshold may differ


def test_float_rule_equals_authors_quantised_rule_on_the_depth_grid():
    d = np.random.default_rng(1).gamma(2.0, 50.0, size=(384, 384)).astype(np.float32)
    q = quantise_depth(d)
    ours = mask_from_depth(torch.from_numpy(d)[None, None], (384, 384), T)[0, 0].numpy().astype(bool)
    theirs = authors_mask(q, (384, 384), 120)
    assert (ours != theirs).sum() <= 2  # exact except float32 rounding at exact ties


def test_quantise_truncates_and_handles_zero_max():
    assert quantise_depth(np.array([0.0, 1.0, 2.0, 3.99, 4.0])).tolist() == [0, 63, 127, 254, 255]
    assert quantise_depth(np.zeros((2, 2))).max() == 0


def test_apply_mask_blanks_rgb():
    frame = np.full((2, 2, 3), 200, np.uint8)
    out = apply_mask(frame, np.array([[True, False], [False, True]]))
    assert out[0, 0].tolist() == [200] * 3 and out[0, 1].tolist() == [0] * 3
