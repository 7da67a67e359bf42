"""The completion record: `batch-done.json` in an input's folder says it holds a complete result, and of what.

sharp-run commits its outputs with summary.json last; the worker then writes this record atomically. It
holds a fingerprint of everything that decides the result (the input path, the bytes of its camera and
segments files, the run options, the sha256 of every model file the run used) and the size of every
output written. A folder is complete when the record's fingerprint is the one this batch would produce
and every output it lists is still there at its size; anything else (no record, other models or
options, a file missing or changed, a kill between the commit and the record) means the input is run
again. A rerun first removes the old record, so a kill during the redo never leaves a stale "done".
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from runtime.core.atomic import atomic_write_text

DONE_NAME = "batch-done.json"
RECORD_FORMAT = "sharp-batch completion record"
RECORD_VERSION = 1
# Run options that cannot change a result: they stay out of the fingerprint, so e.g. another --jobs or
# --threads split of the same machine does not redo finished inputs.
NOT_FINGERPRINTED = ("threads", "progress", "oversubscribe")


def file_sha256(path: str | os.PathLike | None) -> str | None:
    """sha256 of a small input file (camera, segments); None when there is none or it cannot be read."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def fingerprint(input_path: str, options: dict, models: dict[str, str], intrinsics: str | None,
                segments: str | None) -> str:
    """One sha256 over what decides an input's result (see the module docstring)."""
    doc = {
        "version": RECORD_VERSION,
        "input": input_path,
        "options": {k: v for k, v in sorted(options.items()) if k not in NOT_FINGERPRINTED},
        "models": dict(sorted(models.items())),
        "intrinsics_sha256": file_sha256(intrinsics),
        "segments_sha256": file_sha256(segments),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def read_record(folder: str | os.PathLike) -> dict | None:
    try:
        doc = json.loads((Path(folder) / DONE_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("format") == RECORD_FORMAT else None


def complete_record(folder: str | os.PathLike, expected_fingerprint: str) -> dict | None:
    """The folder's record when it proves a complete result with this fingerprint, else None."""
    record = read_record(folder)
    if record is None or record.get("fingerprint") != expected_fingerprint:
        return None
    outputs = record.get("outputs")
    if not isinstance(outputs, dict) or "summary.json" not in outputs:
        return None
    for name, size in outputs.items():
        try:
            if (Path(folder) / name).stat().st_size != size:
                return None
        except OSError:
            return None
    return record


def clear_record(folder: str | os.PathLike) -> None:
    (Path(folder) / DONE_NAME).unlink(missing_ok=True)


def write_record(folder: str | os.PathLike, job: dict, summary: dict, written: list[Path], wall_s: float) -> dict:
    """Write batch-done.json after sharp-run's commit; returns the record."""
    record = {
        "format": RECORD_FORMAT,
        "version": RECORD_VERSION,
        "fingerprint": job["fingerprint"],
        "input": job["input"],
        "intrinsics": job.get("intrinsics"),
        "segments": job.get("segments"),
        "models": {s: m.get("sha256") for s, m in summary.get("models", {}).items()},
        "outputs": {p.name: p.stat().st_size for p in written},
        "frames": summary.get("frames"),
        "actions": summary.get("actions"),
        "frames_per_second": summary.get("frames_per_second"),
        "wall_s": wall_s,
        "untrained": summary.get("untrained"),
    }
    atomic_write_text(Path(folder) / DONE_NAME, json.dumps(record, indent=2) + "\n")
    return record
