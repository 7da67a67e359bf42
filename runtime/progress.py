"""A one-line progress bar on stderr: frames done, frames per second, time left. No dependency.

Redrawn at most a few times a second with a carriage return, so it costs nothing per frame; on a
stream of unknown length (a camera) it shows frames and fps only.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 24


def format_seconds(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:d}:{s:02d}"


def render_line(done: int, total: int | None, elapsed: float) -> str:
    fps = done / elapsed if elapsed > 0 else 0.0
    if total:
        frac = min(done / total, 1.0)
        filled = int(frac * BAR_WIDTH)
        eta = (total - done) / fps if fps > 0 else float("nan")
        left = format_seconds(eta) if eta == eta else "?"
        return (f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {done}/{total} frames "
                f"{fps:.1f} fps, {left} left")
    return f"{done} frames {fps:.1f} fps, {format_seconds(elapsed)} elapsed"


class Progress:
    """`update(done)` per frame; `close()` ends the line. Silent when `enabled` is False."""

    def __init__(self, total: int | None, enabled: bool = True, stream: TextIO | None = None,
                 interval: float = 0.25) -> None:
        self.total = total
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.interval = interval
        self.start = time.monotonic()
        self._last = 0.0
        self._width = 0
        self.done = 0

    def update(self, done: int) -> None:
        self.done = done
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < self.interval and done != self.total:
            return
        self._last = now
        line = render_line(done, self.total, now - self.start)
        pad = max(0, self._width - len(line))
        self._width = len(line)
        self.stream.write("\r" + line + " " * pad)
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._width:
            self.stream.write("\r" + render_line(self.done, self.total, time.monotonic() - self.start) + "\n")
            self.stream.flush()
            self._width = 0
