"""Soft-argmax, lifting and projection against answers worked out by hand and in float64 numpy."""

import numpy as np
import pytest
import torch

from runtime.core.facts import H2O_INTRINSICS
from sharp_ref.geometry import intrinsics_matrix, lift, project, soft_argmax, to_pixels


def peaked(h: int, w: int, points: list[tuple[int, int, float]]) -> torch.Tensor:
    m = torch.zeros(1, 1, h, w)
    for r, c, v in points:
        m[0, 0, r, c] = v
    return m


def test_peak_in_last_column_is_127_over_128():
    xy = soft_argmax(peaked(128, 128, [(5, 127, 1.0)]))
    assert xy[0, 0, 0].item() == pytest.approx(0.9921875, abs=1e-7)
    assert xy[0, 0, 1].item() == pytest.approx(5 / 128, abs=1e-7)


def test_uniform_heatmap_gives_63_5_over_128():
    xy = soft_argmax(torch.full((2, 3, 128, 128), 0.37))
    assert torch.allclose(xy, torch.full_like(xy, 63.5 / 128), atol=1e-6)


def test_two_peaks_weighted_mean_and_xy_order():
    # mass 3 at (row 10, col 20), mass 1 at (row 50, col 100): x = (3*20+100)/4/128, y = (3*10+50)/4/128
    xy = soft_argmax(peaked(128, 128, [(10, 20, 3.0), (50, 100, 1.0)]))
    assert xy[0, 0].tolist() == pytest.approx([40 / 128, 20 / 128], abs=1e-7)


def test_non_square_heatmap_divides_by_its_own_size():
    xy = soft_argmax(peaked(64, 32, [(63, 31, 1.0)]))
    assert xy[0, 0].tolist() == pytest.approx([31 / 32, 63 / 64], abs=1e-7)


def test_soft_argmax_matches_float64_definition_on_random_maps():
    hm = torch.rand(2, 42, 128, 128, generator=torch.Generator().manual_seed(0))
    h = hm.double().numpy()
    p = h / h.sum(axis=(-2, -1), keepdims=True)
    x = (p.sum(-2) * np.arange(128)).sum(-1) / 128
    y = (p.sum(-1) * np.arange(128)).sum(-1) / 128
    got = soft_argmax(hm).numpy()
    assert np.abs(got[..., 0] - x).max() < 1e-6 and np.abs(got[..., 1] - y).max() < 1e-6


def test_to_pixels_uses_each_frames_size():
    xy = torch.tensor([[[0.5, 0.25]], [[0.5, 0.25]]])
    px = to_pixels(xy, torch.tensor([[1280.0, 720.0], [640.0, 480.0]]))
    assert px.tolist() == [[[640.0, 180.0]], [[320.0, 120.0]]]


def test_lift_reproduces_authors_h2o_formula():
    i = H2O_INTRINSICS
    K = intrinsics_matrix(i["fx"], i["fy"], i["cx"], i["cy"])[None]
    uv = torch.tensor([[[100.0, 200.0], [1279.0, 719.0]]])
    z = torch.tensor([[500.0, 321.5]])
    got = lift(uv, z, K)[0].double().numpy()
    Kinv = np.linalg.inv(K[0].double().numpy()).astype(np.float32)  # the authors: float64 inverse, cast to float32
    want = np.stack([z[0].numpy()[j] * (Kinv @ np.array([*uv[0, j].tolist(), 1.0], np.float32)) for j in range(2)])
    assert np.abs(got - want).max() < 1e-3
    assert got[0, 0] == pytest.approx((100.0 - i["cx"]) / i["fx"] * 500.0, rel=1e-6)


def test_lift_then_project_round_trip_with_skew():
    K = intrinsics_matrix(800.0, 780.0, 300.0, 220.0, skew=3.5)[None].repeat(3, 1, 1)
    g = torch.Generator().manual_seed(1)
    uv = torch.rand(3, 42, 2, generator=g) * torch.tensor([640.0, 480.0])
    z = 200 + 600 * torch.rand(3, 42, generator=g)
    xyz = lift(uv, z, K)
    assert torch.allclose(xyz[..., 2], z)
    assert torch.allclose(project(xyz, K), uv, atol=1e-3)
    # against numpy's general inverse in float64
    want = z.double().numpy()[..., None] * (np.linalg.inv(K[0].double().numpy()) @ np.concatenate(
        [uv.double().numpy(), np.ones((3, 42, 1))], -1)[..., None])[..., 0]
    assert np.abs(xyz.double().numpy() - want).max() < 1e-3
