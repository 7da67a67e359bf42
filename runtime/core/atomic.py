"""Write outputs whole or not at all, without trusting the folder they go into.

Every command writes through this module. A run with several outputs (`Staging`) first creates a private
folder inside the output folder (random name, mode 0700, created exclusively by mkdtemp), writes every
file in it, and moves them to their final names with one rename each only when all of them are done; a
failure or an interrupt removes the private folder and whatever output folders this run itself created,
so the output folder is left exactly as it was. A single file (`atomic_write_bytes`) goes to a random
temporary name beside it, created exclusively without following links, then one rename.

So nothing is ever written through a link someone planted (the temporary names are unpredictable and
created with O_EXCL | O_NOFOLLOW, or live in a folder only we can enter), a reader never sees a
half-written file under a final name, and the only files ever deleted are this run's own temporaries
and the private folders of runs that were killed (same owner, process gone). A final name that this run
does not write is never touched.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

STAGING_PREFIX = ".sharp-staging."
_STAGING = re.compile(r"^\.sharp-staging\.(?P<pid>\d+)\.[A-Za-z0-9_]+$")
_EXCLUSIVE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def open_exclusive(path: str | os.PathLike, text: bool = False) -> IO:
    """Create `path` for writing; fails if anything (a file, a link) is already there. Umask permissions."""
    fd = os.open(path, _EXCLUSIVE, 0o666)
    return os.fdopen(fd, "w", encoding="utf-8", newline="\n") if text else os.fdopen(fd, "wb")


def _sync_close(f: IO) -> None:
    f.flush()
    os.fsync(f.fileno())
    f.close()


# --- one file ----------------------------------------------------------------------------------------
def temp_beside(path: Path, suffix: str = ".tmp") -> Path:
    """`.NAME.<pid>.<random><suffix>` next to `path` (keep a real suffix for writers that need one)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(8)}{suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a fresh temporary path (already created, empty) for another writer (cv2, torch) to fill;
    on success it replaces `path`, on any error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(path, suffix)
    open_exclusive(tmp).close()  # reserve the name: nothing planted there can be followed
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_beside(path)
    try:
        f = open_exclusive(tmp)
        try:
            f.write(data)
        finally:
            _sync_close(f)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


# --- a set of files --------------------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _empty_private_folder(folder: Path) -> bool:
    """Remove the files (and links) directly in one of our staging folders, then the folder; never recurse."""
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return False
    for entry in entries:
        if entry.is_dir(follow_symlinks=False):
            return False  # not a layout we make: leave it alone
        try:
            os.unlink(entry.path)
        except FileNotFoundError:
            pass
    try:
        os.rmdir(folder)
    except OSError:
        return False
    return True


def clear_stale_staging(out_dir: str | os.PathLike) -> list[str]:
    """Remove staging folders left in `out_dir` by runs that were killed (ours: same owner, process gone)."""
    removed = []
    try:
        entries = list(os.scandir(out_dir))
    except OSError:
        return removed
    for entry in entries:
        m = _STAGING.match(entry.name)
        if not m or not entry.is_dir(follow_symlinks=False):
            continue
        pid = int(m["pid"])
        try:
            owner = entry.stat(follow_symlinks=False).st_uid
        except OSError:
            continue
        if owner != os.getuid() or pid == os.getpid() or _pid_alive(pid):
            continue
        if _empty_private_folder(Path(entry.path)):
            removed.append(entry.name)
    return removed


class Staging:
    """The outputs of one run: staged in a private folder inside `out_dir`, moved in together or not at all.

    `open()` creates the output folder (recording each level it had to make) and the private folder;
    `path(name)` / `create(name)` give a staged file; `commit()` renames every staged file to its final
    name (in the order asked, the rest in the order staged) and removes the private folder; `discard()`
    removes the private folder and the output folders this run created, if they are empty.
    """

    def __init__(self, out_dir: str | os.PathLike) -> None:
        self.out_dir = Path(out_dir)
        self.dir: Path | None = None
        self._made: list[Path] = []
        self._files: dict[str, Path] = {}

    def open(self) -> "Staging":
        target = Path(os.path.abspath(self.out_dir))
        missing = []
        while not os.path.lexists(target) and target.parent != target:
            missing.append(target)
            target = target.parent
        for folder in reversed(missing):
            try:
                os.mkdir(folder)
            except FileExistsError:
                continue
            self._made.append(folder)
        if not self.out_dir.is_dir():
            raise NotADirectoryError(20, "exists and is not a folder", str(self.out_dir))
        try:
            self.dir = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}.", dir=self.out_dir))
        except BaseException:
            self._remove_made()
            raise
        return self

    def __enter__(self) -> "Staging":
        return self.open() if self.dir is None else self

    def __exit__(self, kind, value, tb) -> None:
        if kind is not None:
            self.discard()

    def path(self, name: str) -> Path:
        """The staged path of final name `name` (a plain file name), for a writer that opens it itself."""
        from runtime.core.validate import plain_file_name

        if self.dir is None:
            raise RuntimeError("Staging.open() first")
        plain_file_name(name)
        staged = self.dir / name
        self._files[name] = staged
        return staged

    def adopt(self, names: Iterable[str]) -> None:
        """Stage files another writer already put into `dir` under these final names."""
        for name in names:
            self.path(name)

    def create(self, name: str, text: bool = False) -> IO:
        return open_exclusive(self.path(name), text=text)

    def write_bytes(self, name: str, data: bytes) -> Path:
        f = self.create(name)
        try:
            f.write(data)
        finally:
            _sync_close(f)
        return self.dir / name

    def write_text(self, name: str, text: str) -> Path:
        return self.write_bytes(name, text.encode("utf-8"))

    @property
    def names(self) -> list[str]:
        return list(self._files)

    def commit(self, order: Iterable[str] = ()) -> list[Path]:
        """Rename every staged file that was written to its final name; returns the final paths."""
        order = [n for n in order if n in self._files]
        names = order + [n for n in self._files if n not in order]
        done = []
        for name in names:
            staged = self._files[name]
            if not os.path.lexists(staged):  # reserved but never written (a writer that was not opened)
                continue
            final = self.out_dir / name
            os.replace(staged, final)
            done.append(final)
        self._files.clear()
        if self.dir is not None:
            _empty_private_folder(self.dir)
            self.dir = None
        return done

    def discard(self) -> None:
        """Remove this run's staged files, its private folder and the output folders it created (if empty)."""
        self._files.clear()
        if self.dir is not None:
            if not _empty_private_folder(self.dir):
                shutil.rmtree(self.dir, ignore_errors=True)  # a writer made a subfolder in our own folder
            self.dir = None
        self._remove_made()

    def _remove_made(self) -> None:
        for folder in reversed(self._made):
            try:
                os.rmdir(folder)  # only if empty: never removes anything but what we made
            except OSError:
                break
        self._made.clear()


def is_staging_name(name: str) -> bool:
    return bool(_STAGING.match(name))

