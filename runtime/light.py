"""Light modes: which frames run the per-frame networks, and which hold the last result.

`--every K` runs depth, pose and the detector on every K-th frame and holds the rest. `--action-only`
runs them only on the frames some action window will sample (20 of each window), which for the
default 64/32 windows is about 40% of the frames. Held frames are marked in frames.jsonl.
"""

from __future__ import annotations

from runtime.core.frame_vector import sample_indices
from runtime.windows import FixedSegments, Segment, SlidingWindows


def planned_frames(segments: list[Segment], clip_length: int) -> set[int]:
    """Every frame index the given segments sample (the uniform rule used at inference)."""
    out: set[int] = set()
    for seg in segments:
        out.update(int(seg.start + i) for i in sample_indices(seg.length, clip_length, "uniform"))
    return out


class FrameSchedule:
    """Decides per frame whether the per-frame networks run (`compute`) or the last result is held."""

    def __init__(self, every: int = 1, action_only: bool = False, *, clip_length: int = 20,
                 window: int = 64, stride: int = 32, segments: list[Segment] | None = None,
                 frame_count: int | None = None) -> None:
        if every < 1:
            raise ValueError(f"--every must be at least 1, got {every}")
        self.every = every
        self.action_only = action_only
        self.clip_length = clip_length
        self.window, self.stride = window, stride
        self.planned: set[int] | None = None
        self.exact = True
        if action_only:
            if segments is not None:
                self.planned = planned_frames(segments, clip_length)
            elif frame_count:
                self.planned = planned_frames(self._windows(frame_count), clip_length)
            else:  # unknown length (camera): full windows exactly; the closing window may hit held frames
                self.exact = False
        self._offsets = set(int(i) for i in sample_indices(window, clip_length, "uniform"))

    def _windows(self, n: int) -> list[Segment]:
        w = SlidingWindows(self.window, self.stride)
        segs = [s for i in range(n) for s in w.add(i)]
        return segs + w.finish()

    def compute(self, index: int, first: bool) -> bool:
        """Run the networks on this frame? The first frame always runs, so there is something to hold."""
        if first:
            return True
        if self.every > 1 and index % self.every:
            return False
        if not self.action_only:
            return True
        if self.planned is not None:
            return index in self.planned
        # streaming: i is sampled by a full window starting at s (a multiple of stride) if i - s is an offset
        s = max(0, (index - self.window + 1 + self.stride - 1) // self.stride * self.stride)
        while s <= index:
            if index - s in self._offsets:
                return True
            s += self.stride
        return False

    def describe(self) -> dict:
        return {"every": self.every, "action_only": self.action_only,
                "planned_frames": None if self.planned is None else len(self.planned),
                "exact": self.exact}


__all__ = ["FrameSchedule", "FixedSegments", "planned_frames"]
