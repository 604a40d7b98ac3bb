"""Crash-safe file writes: a file is either absent or complete, never half written."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["write_atomic", "fsync_dir", "TMP_SUFFIX"]

TMP_SUFFIX = ".part"


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX: the directory entry lives in the folder).

    Windows cannot open a folder for fsync (and makes renames durable itself): no-op there.
    """
    if os.name == "nt":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync, ``os.replace``.

    The temp file sits beside the target so the replace is a same-filesystem rename;
    its name starts with a dot and ends in ``.part`` so dataset loaders never list it.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            written = os.write(fd, view)
            view = view[written:]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    os.replace(tmp, path)
    fsync_dir(path.parent)
