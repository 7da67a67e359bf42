"""Which frames make one action: sliding windows over a stream, or segments read from a file.

Frame ranges are inclusive (start..end), like H2O's start_act..end_act. Sliding windows start every
`stride` frames and span `window` frames; a window is due once its last frame has arrived, so a stream
of unknown length is handled online. When the stream ends, frames not covered by any finished window
get one last, shorter window (starting at the earliest window still open), so every frame, and a clip
shorter than one window, is classified.

Defaults, for H2O: action clips are 22-683 frames, 98 on average. A 64-frame window with stride 32
spans about two thirds of a typical action, so most actions fill at least one window on their own,
its 20 samples are about 3 frames apart (the reference samples a 98-frame clip about 5 apart), and
each frame is seen by two windows.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

DEFAULT_WINDOW = 64
DEFAULT_STRIDE = 32


class SegmentsError(Exception):
    """A --segments file or window setting that cannot be used; the message says which line and why."""


@dataclass(frozen=True)
class Segment:
    start: int
    end: int  # inclusive
    label: int | None = None  # H2O action_label (1..36) when the file gives one
    id: str | None = None
    sequence: str | None = None  # H2O `path`, e.g. subject1/h1/0

    @property
    def length(self) -> int:
        return self.end - self.start + 1


class SlidingWindows:
    """Online sliding windows: `add(index)` returns the windows that are due at that frame."""

    def __init__(self, window: int = DEFAULT_WINDOW, stride: int = DEFAULT_STRIDE) -> None:
        if window < 1 or stride < 1:
            raise SegmentsError(f"--window and --stride must be at least 1 (got {window}, {stride})")
        if stride > window:
            raise SegmentsError(f"--stride {stride} is larger than --window {window}: frames would be skipped")
        self.window = window
        self.stride = stride
        self.last_emitted_end = -1
        self.last_index = -1

    def add(self, index: int) -> list[Segment]:
        self.last_index = index
        start = index - self.window + 1
        if start >= 0 and start % self.stride == 0:
            self.last_emitted_end = index
            return [Segment(start, index)]
        return []

    def earliest_needed(self) -> int:
        """First frame a future window (or the closing one) may use; older frame vectors can be dropped."""
        nxt = self.last_index + 1
        open_start = max(0, ((nxt - self.window) // self.stride + 1) * self.stride) if nxt >= self.window else 0
        return min(open_start, self.last_emitted_end + 1)

    def finish(self) -> list[Segment]:
        """The closing window over frames no finished window covered, if any."""
        if self.last_index < 0 or self.last_emitted_end >= self.last_index:
            return []
        nxt = self.last_index + 1
        first_open = 0 if nxt < self.window else ((nxt - self.window) // self.stride + 1) * self.stride
        return [Segment(first_open, self.last_index)]


class FixedSegments:
    """Segments from a file: each is due when its end frame arrives; ends past the stream are cut at finish."""

    def __init__(self, segments: list[Segment]) -> None:
        self.segments = sorted(segments, key=lambda s: (s.end, s.start))
        self._next = 0
        self.last_index = -1
        self.truncated: list[Segment] = []
        self.skipped: list[Segment] = []

    def add(self, index: int) -> list[Segment]:
        self.last_index = index
        due = []
        while self._next < len(self.segments) and self.segments[self._next].end <= index:
            due.append(self.segments[self._next])
            self._next += 1
        return due

    def earliest_needed(self) -> int:
        pending = self.segments[self._next:]
        return min((s.start for s in pending), default=self.last_index + 1)

    def finish(self) -> list[Segment]:
        out = []
        for s in self.segments[self._next:]:
            if s.start > self.last_index:
                self.skipped.append(s)
            else:
                cut = Segment(s.start, self.last_index, s.label, s.id, s.sequence)
                self.truncated.append(s)
                out.append(cut)
        self._next = len(self.segments)
        return out


def _int(word: str, what: str, where: str) -> int:
    try:
        value = int(word)
    except ValueError:
        raise SegmentsError(f"{where}: {what} is not a whole number: {word!r}") from None
    if value < 0:
        raise SegmentsError(f"{where}: {what} must not be negative, got {value}")
    return value


def _check(seg: Segment, where: str) -> Segment:
    if seg.end < seg.start:
        raise SegmentsError(f"{where}: end {seg.end} is before start {seg.start}")
    return seg


def _parse_h2o(lines: list[tuple[int, str]], header: list[str], name: str) -> list[Segment]:
    """`id path action_label start_act end_act start_frame end_frame`, action_label optional (test split)."""
    cols = {c: i for i, c in enumerate(header)}
    out = []
    for lineno, line in lines:
        words = line.split()
        where = f"{name} line {lineno}"
        if len(words) != len(header):
            raise SegmentsError(f"{where}: expected {len(header)} columns ({' '.join(header)}), got {len(words)}")
        label = _int(words[cols["action_label"]], "action_label", where) if "action_label" in cols else None
        out.append(_check(Segment(
            start=_int(words[cols["start_act"]], "start_act", where),
            end=_int(words[cols["end_act"]], "end_act", where),
            label=label, id=words[cols["id"]], sequence=words[cols["path"]],
        ), where))
    return out


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _parse_csv(lines: list[tuple[int, str]], name: str) -> list[Segment]:
    """`start,end` (optionally a third column: H2O action_label), a header line allowed.

    Only a first row with no number in it is a header (`start,end`); `-5,2` is a row, and an error.
    """
    out = []
    for k, (lineno, line) in enumerate(lines):
        where = f"{name} line {lineno}"
        row = [c.strip() for c in next(csv.reader(io.StringIO(line)))]
        if k == 0 and row and not any(_is_number(c) for c in row):
            continue  # header
        if len(row) not in (2, 3):
            raise SegmentsError(f"{where}: expected start,end (or start,end,action_label), got {line!r}")
        label = _int(row[2], "action_label", where) if len(row) == 3 and row[2] else None
        out.append(_check(Segment(_int(row[0], "start", where), _int(row[1], "end", where), label), where))
    return out


def _matches(sequence: str, input_path: str | None) -> bool:
    if not input_path:
        return False
    parts = Path(input_path).resolve().parts if Path(input_path).exists() else Path(input_path).parts
    seq = tuple(p for p in sequence.replace("\\", "/").split("/") if p)
    return any(parts[i:i + len(seq)] == seq for i in range(len(parts) - len(seq) + 1))


def parse_segments(path: str | Path, input_path: str | None = None, *, every_sequence: bool = False) -> list[Segment]:
    """Read a segments file. An H2O list naming several sequences is filtered to the one in `input_path`."""
    from runtime.core.validate import SEGMENTS_FILE_CAP, InputFileError, read_text_capped

    path = Path(path)
    try:
        text = read_text_capped(path, SEGMENTS_FILE_CAP, "segments file")
    except InputFileError as e:
        raise SegmentsError(str(e)) from None
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise SegmentsError(f"{path}: no segments in the file")
    first = lines[0][1].split()
    if first and first[0] == "id" and "start_act" in first:
        segments = _parse_h2o(lines[1:], first, str(path))
    elif "," in lines[0][1] or (len(lines) > 1 and "," in lines[1][1]):
        segments = _parse_csv(lines, str(path))
    else:
        raise SegmentsError(
            f"{path}: neither an H2O action list (header 'id path [action_label] start_act end_act "
            "start_frame end_frame') nor a start,end CSV"
        )
    if not segments:
        raise SegmentsError(f"{path}: no segments in the file")
    sequences = sorted({s.sequence for s in segments if s.sequence})
    if len(sequences) > 1 and not every_sequence:  # every_sequence: all rows, each naming its sequence
        mine = [s for s in segments if s.sequence and _matches(s.sequence, input_path)]
        if not mine:
            shown = ", ".join(sequences[:5]) + (", ..." if len(sequences) > 5 else "")
            raise SegmentsError(f"{path}: lists {len(sequences)} sequences ({shown}) and none is in the input path "
                                f"{input_path}")
        segments = mine
    return segments
