"""Compiled-model caches: one folder per (engine, model file sha256, settings), next to the models by default.

Compiling a 500 MB graph for an engine takes seconds; the result depends on the file, the engine's
version, the device, the precision and the threads, and on the CPU (the kernels are chosen per ISA). So
each combination gets its own folder, `ROOT/<engine>/<sha256[:16]>-<settings>/`, with ROOT
`MODELS/.sharp-cache` or `--cache-dir`. A changed file, engine upgrade or different CPU never meets a
stale blob; what a start found there (reused, written, or no cache and why) is reported, not guessed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from runtime.core.cpu import cpu_info

CACHE_FOLDER = ".sharp-cache"


def cpu_tag() -> str:
    """8 hex digits naming this CPU model and its ISA features (a blob for AMX kernels is not for Skylake)."""
    info = cpu_info()
    return hashlib.sha256(json.dumps([info["model"], info["features"]], sort_keys=True).encode()).hexdigest()[:8]


def folder_name(sha256: str, settings: dict[str, object]) -> str:
    """`<sha256[:16]>-<v1>-<v2>...` with settings values made file-name safe, in the given order."""
    parts = [re.sub(r"[^A-Za-z0-9.]+", "_", str(v)) for v in settings.values()]
    return "-".join([sha256[:16], *parts])


@dataclass
class CacheFolder:
    """Where one compiled model is cached, or why it is not (`path` None, `reason` says)."""

    path: Path | None
    reason: str = ""

    def snapshot(self) -> dict[str, tuple[int, int]]:
        """name -> (size, mtime_ns) of what the folder holds now (before and after a compile)."""
        if self.path is None or not self.path.is_dir():
            return {}
        out = {}
        for p in self.path.iterdir():
            try:
                st = p.stat()
            except OSError:
                continue
            out[p.name] = (st.st_size, st.st_mtime_ns)
        return out


def cache_folder(models_dir: Path, cache_dir: Path | None, engine: str, sha256: str,
                 settings: dict[str, object]) -> CacheFolder:
    """Create (if needed) and return the folder; a root that cannot be written gives no cache and a reason."""
    root = Path(cache_dir) if cache_dir is not None else Path(models_dir) / CACHE_FOLDER
    path = root / engine / folder_name(sha256, settings)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return CacheFolder(None, f"cannot create {path} ({e.strerror}); pass --cache-dir to cache compiled models")
    if not os.access(path, os.W_OK | os.X_OK):
        return CacheFolder(None, f"{path} is not writable; pass --cache-dir to cache compiled models")
    return CacheFolder(path)


def cache_state(folder: CacheFolder, before: dict, after: dict, loaded_from_cache: bool | None) -> dict:
    """The report of one start: reused (the engine says so and the blob was there before), written, or none."""
    if folder.path is None:
        return {"state": "disabled", "dir": None, "reason": folder.reason}
    if loaded_from_cache or (loaded_from_cache is None and before and before == after):
        state = "reused"
    elif after and after != before:
        state = "written"
    else:
        state = "not written"
    return {"state": state, "dir": str(folder.path), "files": sorted(after)}
