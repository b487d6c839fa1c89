"""Atomic file writes: a reader sees the old file or the whole new one, never a half-written one.

Every writer goes through :func:`atomic_write`: a temporary file in the destination folder
(``mkstemp``), written, flushed and fsynced, given the usual mode (``mkstemp`` makes 0600 files),
then moved over the destination with ``os.replace``; on any error the temporary file is removed
and the destination is left as it was.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any, Callable


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """Call ``write(f)`` on a binary temporary file and move it to ``path`` (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        mask = os.umask(0o022)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any, **dumps_kwargs) -> Path:
    """``json.dumps(obj, **dumps_kwargs)`` plus a newline, atomically."""
    return write_text(path, json.dumps(obj, **dumps_kwargs) + "\n")


def fsync_path(d: str | Path) -> None:
    """fsync a file or a folder (a folder: makes a rename inside it durable); best effort, as
    some file systems refuse."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
