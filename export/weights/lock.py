"""`weights.lock.json`: the sha256 of every weights file, recorded at its first download, checked at every use.

Keys are paths relative to the cache's `weights/` folder (`yolov7-tiny/yolov7-tiny.pt`,
`dpt-hybrid-midas/main/config.json`), so a team can copy one lock file into every cache (or point
`SHARP_WEIGHTS_LOCK` / `--lock` at a committed copy) and all of them then accept exactly those bytes.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from export.weights import WeightsError
from runtime.core.atomic import atomic_write_text

LOCK_NAME = "weights.lock.json"
FORMAT = "sharp-edge weights lock 1"


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class WeightsLock:
    """The recorded hashes; `record` then `save` (atomic) adds one, `expected` reads one."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.files: dict[str, dict] = {}
        if path.exists():
            try:
                doc = json.loads(path.read_text())
                files = doc["files"]
                if doc.get("format") != FORMAT or not isinstance(files, dict):
                    raise ValueError(f"not a {FORMAT!r} file")
                for key, entry in files.items():
                    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
                        raise TypeError(f"entry {key!r} has no sha256")
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise WeightsError(f"{path}: unreadable lock file ({e}); fix or remove it") from None
            self.files = files

    def expected(self, key: str) -> str | None:
        entry = self.files.get(key)
        return entry["sha256"] if entry else None

    def record(self, key: str, sha256: str, size: int, url: str | None) -> None:
        self.files[key] = {"sha256": sha256, "size": size, "url": url,
                           "recorded": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.save()

    def save(self) -> None:
        doc = {"format": FORMAT, "files": dict(sorted(self.files.items()))}
        atomic_write_text(self.path, json.dumps(doc, indent=2) + "\n")
