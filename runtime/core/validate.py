"""The checks every command runs on what a user hands it, before the first frame or the first export.

Numbers are range-checked against what this machine and the models can do (threads at most the CPUs this
process may use, unless the user insists), text files are read with a size cap and only when they are
regular files (`/dev/zero`, a FIFO or a 10 GB log would otherwise hang or exhaust memory), and paths are
resolved and compared up front: an output that would replace an input, or an output folder that is a
file or cannot be written, is refused before any work starts. Torch-free: the runtime, the exporter and
the calibration tool all use it.
"""

from __future__ import annotations

import errno
import math
import os
import stat
from collections.abc import Iterable
from pathlib import Path

# With --oversubscribe, threads may exceed the CPUs, but only up to this many per CPU: 1000 threads on
# 2 cores made a 2-frame run take more than 15 minutes.
OVERSUBSCRIBE_FACTOR = 8
# Size caps for the small text files users give (bytes). A real cam.json is ~200 bytes, an H2O action
# list ~20 KB, a manifest a few KB per model.
CAMERA_FILE_CAP = 64 * 1024
SEGMENTS_FILE_CAP = 8 * 1024 * 1024
MANIFEST_FILE_CAP = 8 * 1024 * 1024


class ValidationError(ValueError):
    """An option or path a user gave cannot be used; the message names it and says why."""


class InputFileError(ValidationError):
    """A text input that is missing, not a regular file, too large or not UTF-8; `problem` lacks the path."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


# --- numbers ---------------------------------------------------------------------------------------
def thread_count(value: int | None, oversubscribe: bool = False, option: str = "--threads") -> int | None:
    """None (the default: every CPU this process may use) or a count in 1..available CPUs.

    Beyond the CPUs only with `oversubscribe`, and never beyond OVERSUBSCRIBE_FACTOR per CPU.
    """
    from runtime.core.cpu import available_cpus  # imports onnxruntime: only when threads are asked for

    if value is None:
        return None
    cpus = available_cpus()
    if value < 1:
        raise ValidationError(f"{option} must be at least 1, got {value}")
    if value > cpus and not oversubscribe:
        raise ValidationError(f"{option} {value} is more than the {cpus} CPU(s) this process may use "
                              "(affinity and cgroup quota); pass --oversubscribe to allow it")
    if value > cpus * OVERSUBSCRIBE_FACTOR:
        raise ValidationError(f"{option} {value} is more than {OVERSUBSCRIBE_FACTOR} threads per CPU "
                              f"({cpus} CPU(s) available to this process); that only thrashes")
    return value


def positive_finite(value: float | None, option: str) -> float | None:
    """None or a finite number > 0 (NaN, infinities, zero and negatives refused)."""
    if value is None:
        return None
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValidationError(f"{option} must be a finite number above 0, got {value!r}")
    return float(value)


def int_in_range(value: int, option: str, low: int, high: int | None = None) -> int:
    if value < low or (high is not None and value > high):
        bound = f"at least {low}" if high is None else f"between {low} and {high}"
        raise ValidationError(f"{option} must be {bound}, got {value}")
    return value


def stage_list(text: str | None, option: str = "--stages") -> list[str] | None:
    """'pose, action' -> ['pose', 'action'] (order kept, duplicates dropped); an empty list is an error."""
    if text is None:
        return None
    names = list(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    if not names:
        raise ValidationError(f"{option} {text!r} names no stage")
    return names


# --- files -----------------------------------------------------------------------------------------
def regular_file(path: str | os.PathLike, what: str = "file") -> Path:
    """`path` if it names a regular file (after links); a clear InputFileError otherwise."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputFileError(path, "no such file") from None
    except NotADirectoryError:
        raise InputFileError(path, "no such file (a parent is not a folder)") from None
    except OSError as e:
        raise InputFileError(path, f"cannot read ({e.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputFileError(path, f"is a folder, expected a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(path, f"is not a regular file (a device, FIFO or socket), expected a {what}")
    return path


def read_bytes_capped(path: str | os.PathLike, cap: int, what: str = "file") -> bytes:
    """At most `cap` bytes of a regular file; a larger one is refused rather than read."""
    path = regular_file(path, what)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise InputFileError(path, f"cannot read ({e.strerror})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # swapped between the stat and the open
            raise InputFileError(path, f"is not a regular file, expected a {what}")
        chunks, size = [], 0
        while size <= cap:
            block = os.read(fd, min(1 << 20, cap + 1 - size))
            if not block:
                break
            chunks.append(block)
            size += len(block)
    except OSError as e:
        raise InputFileError(path, f"cannot read ({e.strerror})") from None
    finally:
        os.close(fd)
    if size > cap:
        raise InputFileError(path, f"is larger than {_bytes(cap)}; a {what} is much smaller (wrong file?)")
    return b"".join(chunks)


def read_text_capped(path: str | os.PathLike, cap: int, what: str = "text file") -> str:
    data = read_bytes_capped(path, cap, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputFileError(path, f"is not a UTF-8 text file, expected a {what}") from None


def _bytes(n: int) -> str:
    return f"{n // (1024 * 1024)} MiB" if n >= 1024 * 1024 else f"{n // 1024} KiB"


# --- names -----------------------------------------------------------------------------------------
def plain_file_name(value: object) -> str:
    """`value` if it is a plain file name (a string, no folder separator, not '.' or '..', no NUL)."""
    if not isinstance(value, str):
        raise ValidationError(f"must be a file name string, got {value!r}")
    if (not value or value in (".", "..") or "/" in value or "\\" in value or "\0" in value
            or os.path.isabs(value) or (os.altsep and os.altsep in value)):
        raise ValidationError(f"must be a plain file name inside the folder (no folders, no '..'), got {value!r}")
    return value


# --- paths -----------------------------------------------------------------------------------------
def _canonical(path: Path) -> Path:
    """The absolute path with the parent's links resolved but the last component kept as written."""
    path = Path(os.path.abspath(path))
    return Path(os.path.realpath(path.parent)) / path.name


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether writing `b` would replace what `a` names: the same path, a link to it, or a hard link."""
    a, b = Path(a), Path(b)
    if _canonical(a) == _canonical(b) or Path(os.path.realpath(a)) == Path(os.path.realpath(b)):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _nearest_existing(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not os.path.lexists(path) and path.parent != path:
        path = path.parent
    return path


def _check_creatable_folder(folder: Path, label: str, is_output: bool = True) -> None:
    """`folder` (the output itself, or an output file's folder) exists as a folder we may write, or can be
    created under one."""
    target = Path(os.path.abspath(folder))
    base = _nearest_existing(target)
    if not base.is_dir():
        where = "exists and is not a folder" if base == target and is_output else f"{base} is a file, not a folder"
        raise ValidationError(f"{label}: {where}")
    if not os.access(base, os.W_OK | os.X_OK):
        raise ValidationError(f"{label}: {base} is not writable (permission denied or read-only)")


def check_output_file(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None] = (),
                      option: str = "--out") -> Path:
    """An output file: not a folder, not one of the inputs, in a folder we can create and write."""
    out = Path(out)
    label = f"output file {out} ({option})"
    if out.is_dir():
        raise ValidationError(f"{label}: is a folder; give a file name")
    for given in inputs:
        if given is not None and same_file(given, out):
            raise ValidationError(f"{label}: would overwrite the input {given}")
    _check_creatable_folder(out.parent, label, is_output=False)
    return out


def check_output_folder(out_dir: str | os.PathLike, final_names: Iterable[str],
                        inputs: Iterable[str | os.PathLike | None] = (), option: str = "--out") -> Path:
    """An output folder: a folder (or creatable), writable, and none of `inputs` under one of its final names."""
    out_dir = Path(out_dir)
    label = f"output folder {out_dir} ({option})"
    if os.path.lexists(out_dir) and not out_dir.is_dir():
        raise ValidationError(f"{label}: exists and is not a folder")
    _check_creatable_folder(out_dir, label)
    finals = [out_dir / n for n in final_names]
    for given in inputs:
        if given is None:
            continue
        for final in finals:
            if same_file(given, final):
                raise ValidationError(f"{label}: writing {final.name} there would replace the input {given}; "
                                      "choose another output folder")
    return out_dir


def describe_os_error(e: OSError) -> str:
    """'no space left on device (/out/x)' rather than '[Errno 28] No space left on device'."""
    text = (e.strerror or errno.errorcode.get(e.errno or 0, "") or str(e)).rstrip(".")
    text = text[:1].lower() + text[1:]
    return f"{text} ({e.filename})" if e.filename else text
