"""Atomic outputs: a file or folder appears complete or not at all, and never half-overwritten.

Clean-up rule: temporary outputs (``.NAME.<tag>.tmp`` beside NAME) and work folders
(``$TMPDIR/rayinit-<tag>-*``) are removed when the writer fails or is interrupted (SIGINT, and SIGTERM
through the command line's handler). A killed process (SIGKILL, power loss) cannot clean up; its
leftovers carry the tag of the process (machine and pid), so the next writer of the same output on
the same machine removes them once that process is gone (``remove_leftovers``,
``remove_stale_work_folders``), and restores an output a killed replacement had moved aside.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import shutil
import socket
import tempfile
import uuid
import zlib
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger("rayinit")

_HOST = f"{zlib.crc32(socket.gethostname().encode()) & 0xFFFF:04x}"
_TAG = r"([0-9a-f]{4})-(\d{1,10})"  # machine, pid


FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)  # no space, quota, a file-size limit


def _nearest_existing(path: Path) -> Path:
    path = Path(path).absolute()
    while not (path.exists() or path == path.parent):
        path = path.parent
    return path


def mount_point(path: Path) -> Path:
    """The mount point of the file system holding ``path`` (or its nearest existing folder)."""
    path = _nearest_existing(path).resolve()
    while not os.path.ismount(path):
        path = path.parent
    return path


def free_bytes(path: str | os.PathLike) -> int:
    """Bytes an unprivileged writer can still use on the file system holding ``path`` (or its nearest
    existing folder)."""
    st = os.statvfs(_nearest_existing(Path(path)))
    return st.f_bavail * st.f_frsize


def size_text(n: float) -> str:
    """``n`` bytes for people: "512 B", "3.4 MB", "1.2 GB"."""
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


class DiskFull(OSError):
    """The disk (or a quota or file-size limit) stopped a write of ``path``; ``str`` is one line naming the
    file system and what is left on it."""

    def __init__(self, path: str | os.PathLike, code: int = errno.ENOSPC, detail: str = "") -> None:
        super().__init__(code, os.strerror(code), str(path))
        self.path = Path(path)
        self.detail = detail
        try:  # now, before the partial output is removed
            self.where = f" ({mount_point(self.path)}, {size_text(free_bytes(self.path))} free)"
        except OSError:
            self.where = ""

    def __str__(self) -> str:
        what = {errno.EDQUOT: "disk quota exceeded", errno.EFBIG: "file too large (a file-size limit)"}.get(
            self.errno, "no space left on the disk")
        return f"cannot write {self.path}: {what}{self.where}{self.detail}"


def _owner() -> str:
    return f"{_HOST}-{os.getpid()}"


def _temp_parts(path: Path) -> tuple[str, str]:
    """The name and suffix temporary siblings of ``path`` carry: the name itself, or where a temporary
    name on it would pass the 255 bytes a file name may have, its start and a hash of it; the suffix
    where it is short."""
    name, suffix = path.name, path.suffix if len(os.fsencode(path.suffix)) <= 16 else ""
    if len(os.fsencode(name)) > 200:
        head = name
        while len(os.fsencode(head)) > 160:
            head = head[:-1]
        name = f"{head}~{zlib.crc32(os.fsencode(name)):08x}"
    return name, suffix


def _temp_sibling(path: Path, tag: str) -> Path:
    """A hidden path beside ``path`` in the same folder, keeping its suffix (some writers need it), named
    after this process."""
    name, suffix = _temp_parts(path)
    return path.parent / f".{name}.{_owner()}-{uuid.uuid4().hex[:6]}.{tag}{suffix}"


def through_links(path: str | os.PathLike) -> Path:
    """``path``, or where it is a symlink (or holds ".."), the path it stands for: outputs are written
    through a link, never over it (the user's link stays), and never at a name like ``a/b/..``."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() or ".." in path.parts else path


def _gone(host: str, pid: str) -> bool:
    """True for the tag of a process of this machine that no longer runs."""
    if host != _HOST:
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError):  # another user's live process; not a pid at all
        return False
    return False


def remove_leftovers(path: str | os.PathLike) -> list[str]:
    """Remove the temporary siblings of ``path`` that killed processes of this machine left; where one
    had moved the old ``path`` aside and died before the new one was in, move the old one back. Returns
    one line per action."""
    path = through_links(path).absolute()
    into, path = _is_mount(path), _anchor(path)
    name, suffix = (re.escape(part) for part in _temp_parts(path))
    pattern = re.compile(rf"\.{name}\.{_TAG}-[0-9a-f]{{6}}\.(tmp|old|probe){suffix}")
    if not path.parent.is_dir():
        return []
    done = []
    for p in sorted(path.parent.iterdir()):
        m = pattern.fullmatch(p.name)
        if not m or not _gone(m[1], m[2]):
            continue
        if m[3] == "old" and into and not any(q for q in path.parent.iterdir() if not q.name.startswith(".")):
            for q in p.iterdir():
                os.replace(q, path.parent / q.name)
            p.rmdir()
            done.append(f"restored {path.parent} from {p.name}, moved aside by a run that was killed (pid "
                        f"{m[2]})")
        elif m[3] == "old" and not into and not (path.exists() or path.is_symlink()):
            os.replace(p, path)
            done.append(f"restored {path} from {p.name}, moved aside by a run that was killed (pid {m[2]})")
        else:
            _remove(p)
            done.append(f"removed {p}, left by a run that was killed (pid {m[2]})")
    return done


def work_folder(prefix: str = "rayinit") -> tempfile.TemporaryDirectory:
    """A temporary work folder ``$TMPDIR/<prefix>-<machine>-<pid>-*`` (removed on exit)."""
    return tempfile.TemporaryDirectory(prefix=f"{prefix}-{_owner()}-")


def _temp_folders() -> list[Path]:
    """Where work folders go: $TMPDIR / $TEMP / $TMP as set, and the folder ``tempfile`` chose (which
    passes over a $TMPDIR it cannot write a byte into: a full disk)."""
    named = [os.environ[k] for k in ("TMPDIR", "TEMP", "TMP") if os.environ.get(k)]
    out: list[Path] = []
    for p in (*named, tempfile.gettempdir()):
        with contextlib.suppress(OSError):
            if Path(p).is_dir() and Path(p).resolve() not in [q.resolve() for q in out]:
                out.append(Path(p))
    return out


def remove_stale_work_folders(prefix: str = "rayinit") -> list[str]:
    """Remove the work folders (``work_folder``) of killed processes of this machine; one line each."""
    pattern = re.compile(rf"{re.escape(prefix)}-{_TAG}-[a-z0-9_]+")
    done = []
    for folder in _temp_folders():
        with contextlib.suppress(OSError):
            for p in sorted(folder.iterdir()):
                m = pattern.fullmatch(p.name)
                if m and p.is_dir() and not p.is_symlink() and _gone(m[1], m[2]):
                    shutil.rmtree(p, ignore_errors=True)
                    done.append(f"removed {p}, the work folder of a run that was killed (pid {m[2]})")
    return done


def _fsync_path(path: Path) -> None:
    """fsync a file, or every file of a folder and the folder itself."""
    if path.is_dir():
        for sub in sorted(path.rglob("*")):
            if sub.is_file():
                _fsync_path(sub)
        _fsync_dir(path)
        return
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # some file systems refuse fsync on folders
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)


def _is_empty_dir(path: Path, ignore: Path | None = None) -> bool:
    return path.is_dir() and not any(p != ignore for p in path.iterdir())


def _is_mount(path: Path) -> bool:
    """True where ``path`` is a folder another file system is mounted on: it cannot be renamed or replaced,
    so an output there is written into it (``atomic_output``)."""
    return path.is_dir() and not path.is_symlink() and os.path.ismount(path)


def _anchor(path: Path) -> Path:
    """The name temporary outputs of ``path`` are made beside: ``path`` itself, or inside it where it is a
    mount point (the same file system as the output, and one that may be writable where its parent is
    not)."""
    return path / (path.name or "out") if _is_mount(path) else path


def check_writable(path: str | os.PathLike, overwrite: bool = False, ignore: Path | None = None) -> Path:
    """Raise FileExistsError if ``path`` exists (an empty folder does not count, nor the entry ``ignore``
    in it) and not ``overwrite``; ValueError if nothing can be created beside it (its nearest existing
    folder is read-only, or a file; inside it where it is a mount point), checked by creating and removing
    a hidden folder there."""
    given, path = path, through_links(path)
    if (path.exists() or path.is_symlink()) and not overwrite and not _is_empty_dir(path, ignore):
        raise FileExistsError(f"{given} already exists; pass --overwrite (overwrite=True) to replace it")
    parent = _anchor(path.absolute()).parent
    while not (parent.exists() or parent.is_symlink()):
        parent = parent.parent
    probe = _temp_sibling(parent / (path.absolute().name or "out"), "probe")
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as err:
        raise ValueError(f"cannot write {given}: {parent} is not a writable folder "
                         f"({err.strerror or type(err).__name__})") from None
    return path


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path (the block creates a file or a folder there) moved to ``path`` on success.

    Raises FileExistsError up front when ``path`` exists (an empty folder does not count) and not
    ``overwrite`` (a symlink: written through, at the path it points to, so the link stays). If the block
    raises, the temporary output is removed and ``path`` is untouched. With
    ``overwrite``, the old output is replaced only once the new one is complete (files: one os.replace;
    folders: old moved aside, new moved in, old deleted). A full disk (or quota, or file-size limit)
    while the block writes raises ``DiskFull`` naming ``path`` and the file system.
    """
    path = through_links(path)
    for line in remove_leftovers(path):
        log.warning("%s", line)
    path = check_writable(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    into = _is_mount(path)
    tmp = _temp_sibling(_anchor(path), "tmp")
    try:
        yield tmp
        if not (tmp.exists() or tmp.is_symlink()):
            raise RuntimeError(f"nothing was written for {path}")
        _fsync_path(tmp)
        check_writable(path, overwrite, ignore=tmp)
        (_commit_into if into else _commit)(tmp, path)
    except OSError as err:
        full = DiskFull(path, err.errno, getattr(err, "detail", "")) if err.errno in FULL_ERRNOS else None
        _remove(tmp)
        if full is not None:  # named after the output, not its temporary path
            raise full from None
        raise
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(path.parent)


def _commit(tmp: Path, path: Path) -> None:
    """Move ``tmp`` to ``path``, replacing what is there only after ``tmp`` is in place."""
    if not (path.exists() or path.is_symlink()) or (tmp.is_file() and path.is_file()):
        os.replace(tmp, path)
        return
    old = _temp_sibling(path, "old")
    os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(old, path)
        raise
    _remove(old)


def _commit_into(tmp: Path, path: Path) -> None:
    """``_commit`` for a mount point ``path`` (which cannot be replaced) and a folder ``tmp`` inside it: what
    ``path`` held is moved aside into a hidden folder in it, ``tmp``'s entries are moved in (one rename
    each), then the old entries are deleted; on a failure the old entries are moved back."""
    if not tmp.is_dir() or tmp.is_symlink():
        raise IsADirectoryError(f"{path} is a mount point: only a folder can be written there")
    old = _temp_sibling(_anchor(path), "old")
    before = [p for p in path.iterdir() if p != tmp]
    if before:
        old.mkdir()
        for p in before:
            os.replace(p, old / p.name)
    try:
        for p in sorted(tmp.iterdir()):
            os.replace(p, path / p.name)
    except BaseException:
        for p in path.iterdir():
            if p not in (tmp, old):
                _remove(p)
        if before:
            for p in old.iterdir():
                os.replace(p, path / p.name)
        _remove(old)
        raise
    tmp.rmdir()
    _remove(old)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, overwrite: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, os.replace)."""
    with atomic_output(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, overwrite: bool = True) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (temp file in the same folder, fsync, os.replace)."""
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)
