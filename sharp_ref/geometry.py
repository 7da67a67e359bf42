"""Soft-argmax, pinhole lifting and projection, for any frame size and any intrinsics (skew allowed).

The authors hard-code u = x * 1280, v = y * 720 and H2O's K; here W, H and K are inputs. With those
values these functions reproduce theirs. ONNX has no matrix inverse, so K^-1 is written in closed form.
"""

from __future__ import annotations

import torch


def soft_argmax(heatmaps: torch.Tensor) -> torch.Tensor:
    """(B,J,h,w) -> (B,J,2) as [x, y] in [0,1): p = h / sum(h); x = sum_j j*p_col[j] / w (no +0.5 offset).

    Computed from the row and column marginals (reductions of 128 values, not 16384), which is the
    same quantity with far less fp32 rounding. Each marginal is reduced with its axis kept and then
    squeezed: the Squeeze between the two reductions stops a graph compiler (OpenVINO does) from merging
    them back into one 16,384-term sum, whose rounding moved uv by ~2e-6 of the frame width (0.002-0.003
    px at 1280, twice the fp32 parity bound) on conv-made heatmaps; with it every engine stays within it.
    """
    h, w = heatmaps.shape[-2:]
    col = heatmaps.sum(dim=-2, keepdim=True).squeeze(-2)  # (B,J,w)
    row = heatmaps.sum(dim=-1, keepdim=True).squeeze(-1)  # (B,J,h)
    total = col.sum(dim=-1)
    cols = torch.arange(w, dtype=heatmaps.dtype, device=heatmaps.device)
    rows = torch.arange(h, dtype=heatmaps.dtype, device=heatmaps.device)
    x = (col * cols).sum(dim=-1) / (total * w)
    y = (row * rows).sum(dim=-1) / (total * h)
    return torch.stack([x, y], dim=-1)


def to_pixels(xy: torch.Tensor, image_size: torch.Tensor) -> torch.Tensor:
    """(B,J,2) normalised [x, y] and (B,2) (W, H) -> (B,J,2) pixels of the original frame."""
    return xy * image_size[:, None, :]


def lift(uv: torch.Tensor, z: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pixels (B,J,2) + depth z (B,J) -> camera-space (B,J,3): [X,Y,Z] = z * K^-1 [u,v,1].

    K = [[fx,s,cx],[0,fy,cy],[0,0,1]] gives y_n = (v - cy)/fy and x_n = (u - cx - s*y_n)/fx.
    """
    fx, s, cx = K[:, 0, 0, None], K[:, 0, 1, None], K[:, 0, 2, None]
    fy, cy = K[:, 1, 1, None], K[:, 1, 2, None]
    yn = (uv[..., 1] - cy) / fy
    xn = (uv[..., 0] - cx - s * yn) / fx
    return torch.stack([xn * z, yn * z, z], dim=-1)


def project(xyz: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-space (B,J,3) -> pixels (B,J,2) with K (B,3,3); the inverse of `lift` for Z > 0."""
    p = xyz @ K.transpose(1, 2)
    return p[..., :2] / p[..., 2:3]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> torch.Tensor:
    return torch.tensor([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float32)
