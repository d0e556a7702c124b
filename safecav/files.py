"""Atomic file writes: a crash or a second run never leaves a half-written or replaced file.

Every writer of the project (checkpoints, metrics, harness results, figures, videos, benchmark
sections) goes through here. Data goes to a temporary file in the target's folder (so the final
rename stays on one file system), is flushed to disk, and is then renamed into place, or
hard-linked when an existing file must not be replaced.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_write_bytes(path: Path, data: bytes, overwrite: bool = True) -> None:
    """Write `data` to `path` through a temp file in the same folder and a rename; with
    `overwrite=False` a hard link instead, which fails (FileExistsError) if `path` exists, so
    a finished file is never replaced."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
    finally:
        if os.path.exists(tmp):  # after a link, or a failure
            os.unlink(tmp)


def write_new(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically, refusing to replace an existing file.

    The bytes go to a temp file in the same folder which is then hard-linked into place:
    the link fails if `path` exists, so a finished result is never overwritten.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data, overwrite=False)


def atomic_write(path: Path, write: Callable[[str], None]) -> Path:
    """Run `write(tmp)` on a temporary file next to `path`, then move it into place; for
    writers that take a file name (matplotlib, ffmpeg) rather than bytes."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a figure or a result is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


__all__ = ["atomic_write", "atomic_write_bytes", "write_new"]
