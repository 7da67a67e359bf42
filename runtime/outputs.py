"""sharp-run's output files, appearing complete or not at all (`runtime.core.atomic.Staging`).

Each output is written into the run's private staging folder inside `--out` and renamed to its final
name only when the run has finished; a run that fails or is interrupted removes its staging folder, and
one that is killed outright leaves only that folder, which the next run clears. A reader never sees a
half-written file under a final name, and no file this run did not write is ever changed or deleted
(an `annotated.mp4` from an earlier `--render` run stays; the new summary says what this run wrote).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import IO, Any

from runtime.core.atomic import Staging, clear_stale_staging

FRAMES_NAME = "frames.jsonl"
ACTIONS_NAME = "actions.jsonl"
SUMMARY_NAME = "summary.json"
VIDEO_NAME = "annotated.mp4"
FINAL_NAMES = (FRAMES_NAME, ACTIONS_NAME, SUMMARY_NAME, VIDEO_NAME)


class OutputError(Exception):
    """The output folder cannot be written; the message names it and says why."""


def _why(e: OSError) -> str:
    return (e.strerror or str(e)).lower()


def prepare_output_dir(out_dir: Path) -> Staging:
    """Create the folder and this run's staging folder in it (which proves it writable); clear killed runs'."""
    out_dir = Path(out_dir)
    if os.path.lexists(out_dir) and not out_dir.is_dir():
        raise OutputError(f"output folder {out_dir}: exists and is not a folder")
    staging = Staging(out_dir)
    try:
        staging.open()
    except NotADirectoryError:
        raise OutputError(f"output folder {out_dir}: a part of the path is a file, not a folder") from None
    except OSError as e:
        raise OutputError(f"output folder {out_dir}: cannot create or write it ({_why(e)})") from None
    clear_stale_staging(out_dir)
    return staging


def _clean(value: Any) -> Any:
    """JSON has no NaN/inf: write null instead, so every line parses everywhere."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


class OutputSet:
    """All outputs of one run: open staged files, commit them together, or discard them together."""

    def __init__(self, out_dir: Path | Staging) -> None:
        self.staging = out_dir if isinstance(out_dir, Staging) else Staging(out_dir)
        if self.staging.dir is None:
            self.staging.open()
        self.out_dir = self.staging.out_dir
        self._handles: dict[str, IO[str]] = {}

    def reserve(self, name: str) -> Path:
        """The staged path for NAME that another writer (the video writer) fills."""
        return self.staging.path(name)

    def jsonl(self, name: str) -> "JsonlWriter":
        try:
            handle = self.staging.create(name, text=True)
        except OSError as e:
            raise OutputError(f"{self.out_dir / name}: cannot create ({_why(e)})") from None
        self._handles[name] = handle
        return JsonlWriter(handle)

    def write_json(self, name: str, doc: Any) -> None:
        self.staging.write_text(name, json.dumps(_clean(doc), indent=2, allow_nan=False) + "\n")

    @property
    def names(self) -> list[str]:
        """The final names this run writes (so far)."""
        return self.staging.names

    def _close_handles(self, sync: bool) -> None:
        for handle in self._handles.values():
            if not handle.closed:
                if sync:
                    handle.flush()
                    os.fsync(handle.fileno())
                handle.close()
        self._handles.clear()

    def commit(self, order: tuple[str, ...] | None = None) -> list[Path]:
        """Rename every staged file to its final name, summary last (the marker of a complete run)."""
        self._close_handles(sync=True)
        names = [n for n in (order or ()) if n != SUMMARY_NAME]
        names += [n for n in self.staging.names if n not in names and n != SUMMARY_NAME]
        return self.staging.commit([*names, SUMMARY_NAME])

    def discard(self) -> None:
        self._close_handles(sync=False)
        self.staging.discard()


class JsonlWriter:
    """One JSON object a line."""

    def __init__(self, handle: IO[str]) -> None:
        self.handle = handle
        self.count = 0

    def write(self, record: dict) -> None:
        self.handle.write(json.dumps(_clean(record), separators=(",", ":"), allow_nan=False))
        self.handle.write("\n")
        self.count += 1
