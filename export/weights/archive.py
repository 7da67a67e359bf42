"""Unpack a downloaded zip/tar safely and find the checkpoint inside it.

A Nextcloud folder share downloads as a zip; a file share as the file itself, which for a torch.save
checkpoint is also a zip (`<name>/data.pkl`, ...), so "is it an archive" asks whether it holds
checkpoint files, not only what its magic bytes say. Every member is checked before anything is
written: no absolute path, no `..`, no link that leaves the folder, no devices; the whole tree is
unpacked into a temporary folder and renamed into place only when complete.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import tarfile
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from export.weights import WeightsError
from runtime.core.atomic import temp_beside

CHECKPOINT_SUFFIXES = (".pth", ".pt", ".ckpt", ".bin", ".safetensors", ".pth.tar")
PREFERRED = ("checkpoint_best.pth", "final.pth", "checkpoint.pth", "model.pth")
MAX_UNPACKED_BYTES = 32 << 30


class UnsafeArchive(WeightsError):
    """An archive member would land outside the target folder (or is a device): nothing is unpacked."""


@dataclass
class Member:
    name: str
    kind: str  # "file", "dir", "symlink", "hardlink"
    size: int = 0
    target: str = ""  # link target as stored


def archive_kind(path: Path) -> str | None:
    """"zip" or "tar" for an archive to unpack; None for a plain file (a torch.save zip included)."""
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            return None
        holds_checkpoint = any(n.lower().endswith(CHECKPOINT_SUFFIXES) for n in names)
        is_torch_file = any(PurePosixPath(n).name == "data.pkl" for n in names)
        return "zip" if holds_checkpoint or not is_torch_file else None
    try:
        return "tar" if tarfile.is_tarfile(path) else None
    except OSError:
        return None


def _members(path: Path, kind: str) -> list[Member]:
    out: list[Member] = []
    if kind == "zip":
        with zipfile.ZipFile(path) as z:
            for info in z.infolist():
                mode = info.external_attr >> 16
                if stat.S_ISLNK(mode):
                    out.append(Member(info.filename, "symlink", target=z.read(info).decode("utf-8", "replace")))
                elif stat.S_IFMT(mode) not in (0, stat.S_IFREG, stat.S_IFDIR):
                    out.append(Member(info.filename, "device"))
                else:
                    out.append(Member(info.filename, "dir" if info.is_dir() else "file", info.file_size))
        return out
    with tarfile.open(path) as t:
        for m in t.getmembers():
            kind_ = ("file" if m.isfile() else "dir" if m.isdir() else "symlink" if m.issym()
                     else "hardlink" if m.islnk() else "device")
            out.append(Member(m.name, kind_, m.size if m.isfile() else 0, m.linkname))
    return out


def _absolute(name: str) -> bool:
    return name.startswith(("/", "\\")) or bool(re.match(r"[A-Za-z]:", name))


def _inside(relative: str) -> bool:
    norm = os.path.normpath(relative.replace("\\", "/"))
    return not _absolute(relative) and norm != ".." and not norm.startswith("../")


def check_members(archive: Path, members: list[Member]) -> None:
    """Raise UnsafeArchive naming the first member that would escape the target folder."""
    total = 0
    for m in members:
        name = m.name.replace("\\", "/")
        if _absolute(m.name):
            raise UnsafeArchive(f"{archive}: refused, member {m.name!r} has an absolute path")
        if ".." in PurePosixPath(name).parts:
            raise UnsafeArchive(f"{archive}: refused, member {m.name!r} climbs out with '..'")
        if m.kind == "device":
            raise UnsafeArchive(f"{archive}: refused, member {m.name!r} is a device, fifo or other special file")
        escapes = (m.kind == "symlink" and (_absolute(m.target) or not _inside(os.path.join(os.path.dirname(name),
                                                                                        m.target)))
                   or m.kind == "hardlink" and not _inside(m.target))  # hard link targets are archive paths
        if escapes:
            raise UnsafeArchive(f"{archive}: refused, link {m.name!r} -> {m.target!r} points out of the folder")
        total += m.size
    if total > MAX_UNPACKED_BYTES:
        raise UnsafeArchive(f"{archive}: refused, it would unpack to {total / 2**30:.1f} GiB")


def _safe_target(root: Path, name: str) -> Path:
    target = root / name.replace("\\", "/")
    real_root = os.path.realpath(root)
    if os.path.commonpath([real_root, os.path.realpath(target.parent)]) != real_root:
        raise UnsafeArchive(f"member {name!r} would be written through a link out of the folder")
    return target


def check_archive(archive: Path) -> tuple[str, list[Member]]:
    """(kind, members) of a zip/tar whose every member is safe to unpack; raises WeightsError otherwise."""
    kind = archive_kind(archive)
    if kind is None:
        raise WeightsError(f"{archive}: not a zip or tar archive")
    try:
        members = _members(archive, kind)
    except (zipfile.BadZipFile, tarfile.TarError, OSError, EOFError) as e:
        raise WeightsError(f"{archive}: a damaged {kind} archive ({e})") from None
    check_members(archive, members)
    return kind, members


def unpack(archive: Path, dest: Path) -> Path:
    """Unpack `archive` into `dest` (replacing it only once the whole archive is out). Returns dest."""
    kind, members = check_archive(archive)
    tmp = temp_beside(dest, ".unpacking")
    tmp.mkdir(parents=True)
    try:
        if kind == "zip":
            with zipfile.ZipFile(archive) as z:
                for m, info in zip(members, z.infolist()):
                    _write(tmp, m, lambda info=info: z.open(info))
        else:
            with tarfile.open(archive) as t:
                for m, tm in zip(members, t.getmembers()):
                    _write(tmp, m, lambda tm=tm: t.extractfile(tm))
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(tmp, dest)
    except (zipfile.BadZipFile, tarfile.TarError, OSError, EOFError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise WeightsError(f"{archive}: cannot unpack ({e})") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _write(root: Path, m: Member, open_member) -> None:
    target = _safe_target(root, m.name)
    if m.kind == "dir":
        target.mkdir(parents=True, exist_ok=True)
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    target = _safe_target(root, m.name)  # parents now exist: re-check through any links among them
    if m.kind == "symlink":
        os.symlink(m.target, target)
    elif m.kind == "hardlink":
        shutil.copyfile(_safe_target(root, m.target), target)
    else:
        with open_member() as src, open(target, "xb") as dst:
            shutil.copyfileobj(src, dst, 1 << 20)


def find_checkpoint(folder: Path, flag: str) -> Path:
    """The one checkpoint file in an unpacked share (checkpoint_best.pth / final.pth preferred)."""
    found = sorted(p for p in folder.rglob("*") if p.is_file() and p.name.lower().endswith(CHECKPOINT_SUFFIXES))
    for name in PREFERRED:
        named = [p for p in found if p.name == name]
        if len(named) == 1:
            return named[0]
    if len(found) == 1:
        return found[0]
    listed = ", ".join(str(p.relative_to(folder)) for p in found) or "no checkpoint file"
    raise WeightsError(f"{folder}: cannot tell which file is the checkpoint ({listed}); "
                       f"give one with --{flag.replace('_', '-')} PATH")
