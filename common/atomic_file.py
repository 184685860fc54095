"""Durable file writes: a reader sees the old file or the new one, never a partial one, and a
failed write (a full disk, say) leaves the old file as it was and no temp file behind.

``write_atomic`` writes a temp file in the target's folder, flushes and fsyncs it, renames it
over the target (``os.replace``) and fsyncs the folder, so that the rename survives a crash.
Every failure is raised as ``WriteError`` (an ``OSError``) naming the file and its cause.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO


class WriteError(OSError):
    """A file could not be written; the file it was to replace is untouched."""

    def __init__(self, path: str | Path, cause: BaseException) -> None:
        code = cause.errno if isinstance(cause, OSError) else None
        if code is None and "No space left on device" in str(cause):
            code = errno.ENOSPC  # torch.save reports a full disk as a RuntimeError
        super().__init__(code, f"cannot write {path}: {type(cause).__name__}: {cause}")
        self.path = Path(path)
        self.cause = cause

    def __str__(self) -> str:
        return self.strerror


def fsync_dir(path: str | Path) -> None:
    """Flush a folder's entries (renames, new and deleted files) to disk; a filesystem that
    cannot sync a folder (``EINVAL``, ``ENOTSUP``) is let be."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)


def write_atomic(
    path: str | Path,
    write: Callable[[BinaryIO], None],
    *,
    keep_previous: str | Path | None = None,
) -> None:
    """Write ``path`` by ``write(f)`` on a binary temp file, atomically and durably. With
    ``keep_previous``, the file replaced is first renamed to that path (in the same folder),
    so that at every instant one of the two holds a complete file. Raises ``WriteError``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_synced(tmp, write)
        _replace(tmp, path, None if keep_previous is None else Path(keep_previous))
        fsync_dir(path.parent)
    except BaseException as err:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if not isinstance(err, Exception):
            raise  # KeyboardInterrupt, SystemExit
        raise WriteError(path, err) from err


def _write_synced(tmp: Path, write: Callable[[BinaryIO], None]) -> None:
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
    with os.fdopen(fd, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def _replace(tmp: Path, path: Path, previous: Path | None) -> None:
    """Rename ``tmp`` over ``path``, ``path`` first to ``previous`` if that is given."""
    if previous is None:
        os.replace(tmp, path)
        return
    moved = True
    try:
        os.replace(path, previous)
    except FileNotFoundError:
        moved = False
    try:
        os.replace(tmp, path)
    except BaseException:
        if moved:  # put the old file back where readers look for it
            with contextlib.suppress(OSError):
                os.replace(previous, path)
        raise


def previous_path(path: str | Path) -> Path:
    """Where ``save_json_atomic`` keeps the file it replaced: ``<name>.prev``."""
    path = Path(path)
    return path.with_name(f"{path.name}.prev")


def save_json_atomic(data: Any, path: str | Path) -> None:
    """Write ``data`` as JSON to ``path`` atomically and durably (``write_atomic``: a reader
    sees the old file or the new one, never a partial one), the file it replaces kept as
    ``previous_path(path)``. Raises ``WriteError`` (an ``OSError``), the old files intact."""
    text = json.dumps(data, indent=1).encode()
    write_atomic(path, lambda f: f.write(text), keep_previous=previous_path(path))
