"""Atomic outputs: a file or folder appears complete or not at all, and never half-overwritten."""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path


def _temp_sibling(path: Path, tag: str) -> Path:
    """A hidden path beside ``path`` in the same folder, keeping its suffix (some writers need it)."""
    return path.parent / f".{path.name}.{uuid.uuid4().hex[:8]}.{tag}{path.suffix}"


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


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def check_writable(path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Raise FileExistsError if ``path`` exists (an empty folder does not count) and not ``overwrite``."""
    path = Path(path)
    if (path.exists() or path.is_symlink()) and not overwrite and not _is_empty_dir(path):
        raise FileExistsError(f"{path} already exists; pass --overwrite (overwrite=True) to replace it")
    return path


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path (the block creates a file or a folder there) moved to ``path`` on success.

    Raises FileExistsError up front when ``path`` exists (an empty folder does not count) and not
    ``overwrite``. If the block raises, the temporary output is removed and ``path`` is untouched. With
    ``overwrite``, the old output is replaced only once the new one is complete (files: one os.replace;
    folders: old moved aside, new moved in, old deleted).
    """
    path = check_writable(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path, "tmp")
    try:
        yield tmp
        if not (tmp.exists() or tmp.is_symlink()):
            raise RuntimeError(f"nothing was written for {path}")
        _fsync_path(tmp)
        check_writable(path, overwrite)
        _commit(tmp, path)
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
