"""Where frames come from: a video file, a folder of frames, or a camera, as one streaming iterator.

Frames are decoded one at a time and handed on as (index, timestamp, RGB uint8); nothing keeps them, so
memory does not grow with the length of the input. Opening reads the first frame, so a missing,
unreadable or empty input fails before any output is created.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_FOLDER_FPS = 30.0  # H2O is recorded at 30 fps


class SourceError(Exception):
    """The input cannot be read as frames; the message names it and says why."""


@dataclass(frozen=True)
class Frame:
    index: int
    timestamp: float  # seconds from the first frame
    rgb: np.ndarray  # (H,W,3) uint8


def _natural_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


class FrameSource:
    """Base: `kind`, `description`, `fps`, `frame_count` (None when unknown) and iteration over frames."""

    kind = "source"

    def __init__(self, description: str, fps: float, frame_count: int | None) -> None:
        self.description = description
        self.fps = fps
        self.frame_count = frame_count
        self.frame_size: tuple[int, int] | None = None  # (W, H) of the first frame, read at open

    def __iter__(self) -> Iterator[Frame]:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"kind": self.kind, "path": self.description, "fps": self.fps, "frame_count": self.frame_count}


def _bgr_to_rgb(image: np.ndarray, where: str) -> np.ndarray:
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    raise SourceError(f"{where}: unsupported image layout {image.shape}")


class _CaptureSource(FrameSource):
    """cv2.VideoCapture (file or camera): the first frame is read at open and replayed first."""

    def __init__(self, capture: cv2.VideoCapture, description: str, fps: float, frame_count: int | None,
                 live: bool) -> None:
        super().__init__(description, fps, frame_count)
        self.capture = capture
        self.live = live
        ok, first = capture.read()
        if not ok or first is None:
            capture.release()
            raise SourceError(f"{description}: no frames could be read (empty or undecodable)")
        self._first: np.ndarray | None = first
        self.frame_size = (first.shape[1], first.shape[0])
        self._t0 = time.monotonic()

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        while True:
            if self._first is not None:
                bgr, self._first = self._first, None
            else:
                ok, bgr = self.capture.read()
                if not ok or bgr is None:
                    break
            if self.live:
                stamp = time.monotonic() - self._t0
            else:
                stamp = index / self.fps if self.fps > 0 else float(index)
            yield Frame(index, stamp, _bgr_to_rgb(bgr, self.description))
            index += 1
        self.close()

    def close(self) -> None:
        self.capture.release()


class VideoFileSource(_CaptureSource):
    kind = "video"

    def __init__(self, path: Path) -> None:
        if not path.exists():
            raise SourceError(f"{path}: no such file")
        if not path.is_file():
            raise SourceError(f"{path}: not a file")
        try:
            with open(path, "rb"):
                pass
        except OSError as e:
            raise SourceError(f"{path}: cannot read ({e.strerror})") from None
        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise SourceError(f"{path}: not a video OpenCV can decode")
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        super().__init__(capture, str(path), fps if fps > 0 else DEFAULT_FOLDER_FPS, count if count > 0 else None,
                         live=False)


class CameraSource(_CaptureSource):
    kind = "camera"

    def __init__(self, index: int) -> None:
        capture = cv2.VideoCapture(index)
        if not capture.isOpened():
            raise SourceError(f"camera {index}: cannot be opened")
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        super().__init__(capture, f"camera {index}", fps, None, live=True)


class FolderSource(FrameSource):
    """Image files in natural order (000009.png before 000010.png); an H2O `cam4/rgb` folder works as is."""

    kind = "folder"

    def __init__(self, path: Path, fps: float = DEFAULT_FOLDER_FPS) -> None:
        try:
            files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                           key=_natural_key)
        except OSError as e:
            raise SourceError(f"{path}: cannot list the folder ({e.strerror})") from None
        if not files:
            raise SourceError(f"{path}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        super().__init__(str(path), fps, len(files))
        self.files = files
        self._first = self._read(files[0])
        self.frame_size = (self._first.shape[1], self._first.shape[0])

    def _read(self, path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SourceError(f"{path}: not an image OpenCV can read")
        return _bgr_to_rgb(image, str(path))

    def __iter__(self) -> Iterator[Frame]:
        for index, path in enumerate(self.files):
            if index == 0 and self._first is not None:
                rgb, self._first = self._first, None
            else:
                rgb = self._read(path)
            yield Frame(index, index / self.fps, rgb)


def open_source(spec: str, fps: float | None = None) -> FrameSource:
    """INPUT as given on the command line: a camera index (digits), a folder of frames, or a video file."""
    if spec.isdigit() and not Path(spec).exists():
        return CameraSource(int(spec))
    path = Path(spec)
    if path.is_dir():
        return FolderSource(path, fps or DEFAULT_FOLDER_FPS)
    source = VideoFileSource(path)
    if fps:
        source.fps = fps
    return source
