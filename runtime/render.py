"""annotated.mp4: each frame with both hand skeletons, the object box and the latest action.

Drawn while streaming, so the action shown is the last one decided by then (a window is decided when
its last frame arrives): the label lags the video by up to one window, as it would on a live camera.
Written as mp4v with cv2.VideoWriter to a temporary name that `OutputSet` renames at the end.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from runtime.core.facts import HAND_BONES, JOINTS_PER_HAND
from runtime.models import DetectedObject, Hands
from runtime.outputs import OutputError

HAND_COLOURS_BGR = ((255, 128, 0), (0, 128, 255))  # left blue-ish, right orange
ABSENT_COLOUR_BGR = (128, 128, 128)
BOX_COLOUR_BGR = (0, 220, 0)
TEXT_COLOUR_BGR = (255, 255, 255)


def draw_hands(image_bgr: np.ndarray, hands: Hands) -> None:
    thick = max(1, round(image_bgr.shape[0] / 360))
    for hand in range(2):
        colour = HAND_COLOURS_BGR[hand] if hands.present[hand] else ABSENT_COLOUR_BGR
        pts = hands.uv[hand * JOINTS_PER_HAND:(hand + 1) * JOINTS_PER_HAND]
        if not np.all(np.isfinite(pts)):
            continue
        p = np.round(pts).astype(np.int32)
        for a, b in HAND_BONES:
            cv2.line(image_bgr, tuple(int(v) for v in p[a]), tuple(int(v) for v in p[b]), colour, thick,
                     cv2.LINE_AA)
        for q in p:
            cv2.circle(image_bgr, (int(q[0]), int(q[1])), thick + 1, colour, -1, cv2.LINE_AA)


def draw_object(image_bgr: np.ndarray, obj: DetectedObject | None) -> None:
    if obj is None:
        return
    x0, y0, x1, y1 = (int(round(float(v))) for v in obj.box_xyxy)
    thick = max(1, round(image_bgr.shape[0] / 360))
    cv2.rectangle(image_bgr, (x0, y0), (x1, y1), BOX_COLOUR_BGR, thick)
    cv2.putText(image_bgr, f"{obj.name} {obj.score:.2f}", (x0, max(0, y0 - 6)), cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * thick, BOX_COLOUR_BGR, thick, cv2.LINE_AA)


def draw_caption(image_bgr: np.ndarray, text: str) -> None:
    scale = image_bgr.shape[0] / 720
    org = (int(12 * scale) + 2, int(36 * scale) + 8)
    cv2.putText(image_bgr, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.9 * scale, (0, 0, 0), max(2, int(5 * scale)),
                cv2.LINE_AA)
    cv2.putText(image_bgr, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.9 * scale, TEXT_COLOUR_BGR,
                max(1, int(2 * scale)), cv2.LINE_AA)


class AnnotatedVideo:
    """Opened on the first frame (its size fixes the video's); frames of another size are resized to it."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = Path(path)
        self.fps = fps if fps and fps > 0 else 30.0
        self.writer: cv2.VideoWriter | None = None
        self.size: tuple[int, int] | None = None
        self.frames = 0

    def write(self, frame_rgb: np.ndarray, hands: Hands | None, obj: DetectedObject | None, caption: str) -> None:
        bgr = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR)
        if hands is not None:
            draw_hands(bgr, hands)
        draw_object(bgr, obj)
        draw_caption(bgr, caption)
        if self.writer is None:
            self.size = (bgr.shape[1], bgr.shape[0])
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self.size)
            if not self.writer.isOpened():
                raise OutputError(f"{self.path}: OpenCV cannot open an mp4v video writer")
        if (bgr.shape[1], bgr.shape[0]) != self.size:
            bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
        self.writer.write(bgr)
        self.frames += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None
