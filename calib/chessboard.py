"""Chessboard calibration with OpenCV: from images, a folder of images, or a video, to `Intrinsics`.

For users whose camera is not H2O's cam4: metric 3D joints need this camera's own focal length and
principal point. The reprojection error is reported so a bad calibration is visible, not silent.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from runtime.core.intrinsics import Intrinsics, IntrinsicsError

IMAGE_SUFFIXES: frozenset[str] = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"})
# Distortion models: name -> (calibrateCamera flags, number of coefficients kept; 0 = none).
DIST_MODELS: dict[str, tuple[int, int]] = {
    "none": (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, 0),
    "4": (cv2.CALIB_FIX_K3, 4),  # k1 k2 p1 p2
    "5": (0, 5),  # k1 k2 p1 p2 k3, OpenCV's default
}
MIN_VIEWS = 4
DETECT_MAX_SIDE = 1280  # larger frames are searched downscaled, then refined at full resolution
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


class CalibrationError(ValueError):
    """The input cannot give a calibration (unreadable, no board found, too few views, ...)."""


@dataclass(frozen=True)
class CalibrationResult:
    """The camera plus the evidence for it: overall and per-view RMS reprojection error in pixels."""

    intrinsics: Intrinsics
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    views: tuple[str, ...]  # names of the images/frames used
    rejected: tuple[str, ...]  # names where no board was found

    def summary(self) -> str:
        k = self.intrinsics
        worst = max(self.per_view_rms_px)
        return (
            f"fx={k.fx:.2f} fy={k.fy:.2f} cx={k.cx:.2f} cy={k.cy:.2f} at {k.width}x{k.height}; "
            f"RMS reprojection error {self.rms_px:.3f} px over {len(self.views)} views "
            f"(worst view {worst:.3f} px; {len(self.rejected)} without a board)"
        )


def parse_pattern(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners per row and per column, as OpenCV counts them."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX*]\s*(\d+)\s*", text)
    if not m:
        raise CalibrationError(f"pattern must look like 9x6 (inner corners per row x per column), got {text!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    if cols < 2 or rows < 2:
        raise CalibrationError(f"pattern needs at least 2x2 inner corners, got {text!r}")
    return cols, rows


def board_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner-corner positions on the board plane (z = 0) in millimetres, in OpenCV's detection order."""
    cols, rows = pattern
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)  # row by row, x fastest
    pts = np.zeros((cols * rows, 3), np.float32)
    pts[:, :2] = grid * float(square_mm)
    return pts


def iter_frames(source: str | os.PathLike, every: int = 1) -> Iterator[tuple[str, np.ndarray]]:
    """(name, grayscale image) from an image file, a folder of images, or every `every`-th video frame."""
    src = Path(source)
    if not src.exists():
        raise CalibrationError(f"{src}: not found")
    if not src.is_dir() and not src.is_file():
        raise CalibrationError(f"{src}: not a regular file (a device, FIFO or socket)")
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise CalibrationError(f"{src}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in this folder")
        for f in files:
            yield f.name, _read_gray(f)
        return
    if src.suffix.lower() in IMAGE_SUFFIXES:
        yield src.name, _read_gray(src)
        return
    cap = cv2.VideoCapture(str(src))
    try:
        if not cap.isOpened():
            raise CalibrationError(f"{src}: cannot open as an image or a video")
        index, got_any = 0, False
        while cap.grab():
            if index % every == 0:
                ok, frame = cap.retrieve()
                if ok and frame is not None:
                    got_any = True
                    yield f"{src.name}#{index}", cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame
            index += 1
        if not got_any:
            raise CalibrationError(f"{src}: no frames could be decoded")
    finally:
        cap.release()


def _read_gray(path: Path) -> np.ndarray:
    from runtime.sources import read_image  # signature checked first, decoder chatter on stderr silenced

    img = read_image(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"{path}: cannot read this image")
    return img


def find_corners(gray: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 1, 2) float32, or None when the whole board is not visible."""
    h, w = gray.shape[:2]
    scale = min(1.0, DETECT_MAX_SIDE / max(h, w))
    small = gray if scale == 1.0 else cv2.resize(gray, (round(w * scale), round(h * scale)),
                                                 interpolation=cv2.INTER_AREA)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(small, pattern, flags=flags)
    if not found:
        return None
    if scale != 1.0:  # back to full-resolution pixel-centre coordinates
        corners = ((corners + 0.5) / np.float32(scale) - 0.5).astype(np.float32)
    # Refinement window: well inside one square, so it never sees a neighbouring corner.
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=0), axis=2).min())
    half = int(np.clip(spacing / 4.0, 2, 11))
    return cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)


def calibrate(
    source: str | os.PathLike,
    pattern: tuple[int, int],
    square_mm: float,
    every: int = 1,
    max_views: int = 60,
    dist_model: str = "5",
) -> CalibrationResult:
    """Find the board in every frame of `source`, then calibrate on up to `max_views` evenly spread views."""
    if not square_mm > 0 or not np.isfinite(square_mm):
        raise CalibrationError(f"square size must be a positive number of millimetres, got {square_mm!r}")
    if every < 1:
        raise CalibrationError(f"every must be at least 1, got {every}")
    if max_views < MIN_VIEWS:
        raise CalibrationError(f"max views must be at least {MIN_VIEWS}, got {max_views}")
    if dist_model not in DIST_MODELS:
        raise CalibrationError(f"distortion model must be one of {', '.join(DIST_MODELS)}, got {dist_model!r}")
    names: list[str] = []
    found: list[np.ndarray] = []
    rejected: list[str] = []
    size: tuple[int, int] | None = None
    for name, gray in iter_frames(source, every):
        here = (gray.shape[1], gray.shape[0])
        if size is None:
            size = here
        elif here != size:
            raise CalibrationError(f"{name}: size {here[0]}x{here[1]} differs from the first image's "
                                   f"{size[0]}x{size[1]}; calibrate one resolution at a time")
        corners = find_corners(gray, pattern)
        if corners is None:
            rejected.append(name)
        else:
            names.append(name)
            found.append(corners)
    if len(found) < MIN_VIEWS:
        raise CalibrationError(
            f"{source}: the {pattern[0]}x{pattern[1]} board was found in {len(found)} of "
            f"{len(found) + len(rejected)} images; need at least {MIN_VIEWS}. Check --pattern counts inner corners"
        )
    if len(found) > max_views:
        keep = np.linspace(0, len(found) - 1, max_views).round().astype(int)
        names, found = [names[i] for i in keep], [found[i] for i in keep]
    assert size is not None
    return calibrate_views(found, size, pattern, square_mm, dist_model, names, rejected)


def calibrate_views(
    corners: Sequence[np.ndarray],
    image_size: tuple[int, int],
    pattern: tuple[int, int],
    square_mm: float,
    dist_model: str = "5",
    names: Sequence[str] | None = None,
    rejected: Sequence[str] = (),
) -> CalibrationResult:
    """cv2.calibrateCamera on detected corners; per-view RMS from reprojecting with the solved poses."""
    flags, n_coeffs = DIST_MODELS[dist_model]
    obj = board_points(pattern, square_mm)
    objs = [obj] * len(corners)
    imgs = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in corners]
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, image_size, None, None, flags=flags)
    except cv2.error as err:
        raise CalibrationError(f"OpenCV could not calibrate: {err.err}") from None
    per_view = []
    for o, im, r, t in zip(objs, imgs, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - im) ** 2, axis=2)))))
    dist = dist.reshape(-1)
    try:
        intr = Intrinsics(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=image_size[0], height=image_size[1],
            dist=tuple(float(d) for d in dist[:n_coeffs]) if n_coeffs else None,
        )
    except IntrinsicsError as err:
        raise CalibrationError(f"calibration gave an implausible camera ({err.problem}); "
                               "use more views with the board tilted in different directions") from None
    return CalibrationResult(
        intrinsics=intr,
        rms_px=float(rms),
        per_view_rms_px=tuple(per_view),
        views=tuple(names) if names is not None else tuple(f"view{i}" for i in range(len(imgs))),
        rejected=tuple(rejected),
    )
