"""Reading a file a user names, with a size limit: never a device, a FIFO or a flood.

``/dev/zero`` named as a mission grew the reader to gigabytes and a FIFO blocked it
forever. Anything but a regular file is refused before it is opened for reading (and
opened non-blocking, in case it was swapped since), and the read stops one byte past
the limit, so a file that grows meanwhile is still refused.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["FileRefused", "read_bounded"]


class FileRefused(ValueError):
    """The path is not a regular file, or holds more than the limit; ``str`` says which."""


def read_bounded(path: str | os.PathLike, max_bytes: int) -> bytes:
    """The bytes of regular file ``path`` if it holds at most ``max_bytes``.

    Raises ``FileNotFoundError``/``OSError`` as ``open`` would, ``IsADirectoryError`` for
    a folder, and ``FileRefused`` for a device, FIFO or socket, or a file over the limit.
    """
    path = Path(path)
    st = path.stat()
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(21, "is a folder", str(path))
    if not stat.S_ISREG(st.st_mode):
        raise FileRefused("not a regular file (a device, FIFO or socket)")
    if st.st_size > max_bytes:
        raise FileRefused(f"{st.st_size} bytes, over the {max_bytes}-byte limit")
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise FileRefused("not a regular file (a device, FIFO or socket)")
        # sized by the file, not the limit: read(n) allocates n bytes before it reads
        data = f.read(min(st.st_size, max_bytes) + 1)
        if max_bytes >= len(data) > st.st_size:  # it grew since stat: read on to the limit
            data += f.read(max_bytes + 1 - len(data))
    if len(data) > max_bytes:
        raise FileRefused(f"more than the {max_bytes}-byte limit")
    return data
