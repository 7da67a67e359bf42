"""The user's camera at every frame size a run meets, and the lens-distortion step the graphs leave out."""

from __future__ import annotations

import cv2
import numpy as np

from runtime.core.intrinsics import Intrinsics, IntrinsicsError
from runtime.models import Hands
from runtime.sources import Frame


class Camera:
    """The user's intrinsics at each frame size met (scaled from the calibrated size when they differ)."""

    def __init__(self, intrinsics: Intrinsics, force_aspect: bool = False) -> None:
        self.base = intrinsics
        self.force_aspect = force_aspect
        self._by_size: dict[tuple[int, int], Intrinsics] = {}

    def at(self, width: int, height: int) -> Intrinsics:
        key = (width, height)
        if key not in self._by_size:
            self._by_size[key] = self.base.scaled_to(width, height, force=self.force_aspect)
        return self._by_size[key]

    def for_frame(self, frame: Frame, width: int, height: int, where: str) -> Intrinsics:
        """The intrinsics at this frame's size, checked on every frame by the rule a folder of images gets:
        scaled when the aspect ratio holds, an error otherwise. A video frame coded at another size than
        OpenCV hands over (it rescales mid-stream size changes to the first size) is checked at that size."""
        try:
            if frame.coded_size is not None and frame.coded_size != (width, height):
                self.at(*frame.coded_size)
            return self.at(width, height)
        except IntrinsicsError as err:
            coded = (f" (coded at {frame.coded_size[0]}x{frame.coded_size[1]}, decoded as {width}x{height})"
                     if frame.coded_size not in (None, (width, height)) else "")
            raise IntrinsicsError(f"frame {frame.index}{coded}: {err.problem}", where) from None


def undistorted_xyz(hands: Hands, cam: Intrinsics) -> np.ndarray:
    """Camera-space joints with lens distortion removed: z * undistort(uv) (the graph lifts with a pinhole)."""
    if cam.dist is None or not any(cam.dist):
        return hands.xyz_mm
    normalised = cv2.undistortPoints(hands.uv.reshape(-1, 1, 2).astype(np.float64), cam.matrix(),
                                     cam.dist_coeffs()).reshape(-1, 2)
    z = hands.z_mm.astype(np.float64)
    return np.stack([normalised[:, 0] * z, normalised[:, 1] * z, z], axis=-1).astype(np.float32)
