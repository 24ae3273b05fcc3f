"""Atomic file writes: a reader (or a rerun after a crash) sees the old file or the new one, never half."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable


def write_atomic(path: Path, write: Callable[[BinaryIO], object], mode: int = 0o644) -> None:
    """Write ``path`` with ``write(f)`` on a temporary file in its directory, synced and renamed over it
    (a kill mid-write leaves the old file); the file gets permissions ``mode``. Streams: what ``write``
    writes is never held in memory whole. An OSError once the folder exists names ``path`` (not the
    temporary file, nor no file at all as a write's error does on a full disk); a folder on the way
    that is a file is a NotADirectoryError naming it (mkdir says only "File exists")."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        blocking = next(p for p in (path.parent, *path.parent.parents) if p.exists())
        raise NotADirectoryError(errno.ENOTDIR, "is a file, not a directory", os.fspath(blocking)) from None
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)  # mkstemp makes it private; an artifact is an ordinary file
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and e.errno is not None:
            raise OSError(e.errno, e.strerror, os.fspath(path)) from None  # the same subclass (PermissionError ...)
        raise


def write_bytes_atomic(path: Path, data: bytes, mode: int = 0o644) -> None:
    """`write_atomic` of ``data``."""
    write_atomic(path, lambda f: f.write(data), mode)


def write_text_atomic(path: Path, text: str, mode: int = 0o644) -> None:
    write_bytes_atomic(path, text.encode("utf-8"), mode)
