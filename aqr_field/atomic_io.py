"""Crash-safe file writes: a file is either absent or complete, never half written.

Every file a user keeps (Q-tables, packages, plans, frames, labels, reports, run
records) is written through here: a temp file beside the target, fsync, then a rename.
"""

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


def write_atomic(path: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync, then rename.

    The temp file sits beside the target so the rename stays on one filesystem; its name
    starts with a dot and ends in ``.part`` so dataset loaders never list it. With
    ``overwrite=False`` an existing ``path`` raises ``FileExistsError`` and is left
    alone, even if it appears while we write (a hard link cannot replace a file).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        if overwrite:
            os.replace(tmp, path)
        else:
            _link_new(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)


def _link_new(tmp: Path, path: Path) -> None:
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError:  # filesystems without hard links (FAT sticks): check, then rename
        if path.exists():
            raise FileExistsError(path) from None
        os.replace(tmp, path)
