"""Output files that appear complete or not at all.

Each output is written under a temporary name in the output folder (`.NAME.<pid>.tmp`) and renamed
to NAME only when the run has finished; a run that is interrupted or fails removes its temporaries,
and one that is killed outright leaves only temporaries, which the next run clears. So a reader never
sees a half-written file under a final name, whatever happens to the writer.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import IO, Any

FRAMES_NAME = "frames.jsonl"
ACTIONS_NAME = "actions.jsonl"
SUMMARY_NAME = "summary.json"
VIDEO_NAME = "annotated.mp4"
FINAL_NAMES = (FRAMES_NAME, ACTIONS_NAME, SUMMARY_NAME, VIDEO_NAME)
_TMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.tmp(?P<ext>\.[a-z0-9]+)?$")


class OutputError(Exception):
    """The output folder cannot be written; the message names it and says why."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def prepare_output_dir(out_dir: Path) -> Path:
    """Create the folder, prove it is writable, and remove temporaries left by killed runs."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"output folder {out_dir}: exists and is not a folder") from None
    except OSError as e:
        raise OutputError(f"output folder {out_dir}: cannot create it ({e.strerror})") from None
    if not out_dir.is_dir():
        raise OutputError(f"output folder {out_dir}: exists and is not a folder")
    probe = out_dir / f".write-test.{os.getpid()}.tmp"
    try:
        with open(probe, "w") as f:
            f.write("ok")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"output folder {out_dir}: not writable ({e.strerror})") from None
    for p in out_dir.iterdir():
        m = _TMP.match(p.name)
        if m and m["name"] in FINAL_NAMES and not (int(m["pid"]) != os.getpid() and _pid_alive(int(m["pid"]))):
            p.unlink(missing_ok=True)
    return out_dir


def temp_path(out_dir: Path, name: str) -> Path:
    """The temporary name for NAME; keeps the extension last so writers that sniff it (cv2) still work."""
    ext = Path(name).suffix
    return Path(out_dir) / f".{name}.{os.getpid()}.tmp{ext}"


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
    """All outputs of one run: open temporaries, commit them together, or discard them together."""

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = Path(out_dir)
        self._temps: dict[str, Path] = {}
        self._handles: dict[str, IO[str]] = {}

    def reserve(self, name: str) -> Path:
        """A temporary path for NAME that another writer (the video writer) fills."""
        path = temp_path(self.out_dir, name)
        self._temps[name] = path
        return path

    def jsonl(self, name: str) -> "JsonlWriter":
        path = self.reserve(name)
        try:
            handle = open(path, "w", encoding="utf-8")
        except OSError as e:
            raise OutputError(f"{path}: cannot create ({e.strerror})") from None
        self._handles[name] = handle
        return JsonlWriter(handle)

    def write_json(self, name: str, doc: Any) -> None:
        path = self.reserve(name)
        with open(path, "w", encoding="utf-8") as f:
            json.dump(_clean(doc), f, indent=2, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())

    def _close_handles(self, sync: bool) -> None:
        for handle in self._handles.values():
            if not handle.closed:
                if sync:
                    handle.flush()
                    os.fsync(handle.fileno())
                handle.close()
        self._handles.clear()

    def commit(self, order: tuple[str, ...] | None = None) -> list[Path]:
        """Rename every temporary to its final name (summary last, as the marker of a complete run).

        Final names this run did not write are removed, so the folder never mixes two runs' outputs.
        """
        self._close_handles(sync=True)
        names = list(order or ())
        names += [n for n in self._temps if n not in names and n != SUMMARY_NAME]
        if SUMMARY_NAME in self._temps and SUMMARY_NAME not in names:
            names.append(SUMMARY_NAME)
        done = []
        for name in names:
            if name not in self._temps:
                continue
            final = self.out_dir / name
            os.replace(self._temps.pop(name), final)
            done.append(final)
        for name in FINAL_NAMES:  # e.g. annotated.mp4 of an earlier --render run: not this run's
            if self.out_dir / name not in done:
                (self.out_dir / name).unlink(missing_ok=True)
        return done

    def discard(self) -> None:
        self._close_handles(sync=False)
        for path in self._temps.values():
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass
        self._temps.clear()


class JsonlWriter:
    """One JSON object a line."""

    def __init__(self, handle: IO[str]) -> None:
        self.handle = handle
        self.count = 0

    def write(self, record: dict) -> None:
        self.handle.write(json.dumps(_clean(record), separators=(",", ":"), allow_nan=False))
        self.handle.write("\n")
        self.count += 1
