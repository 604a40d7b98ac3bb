"""One aqr-fly per run folder: an exclusive lock on the folder itself while a run writes it.

An ``flock`` on the folder's own descriptor, which the kernel drops when the process
ends, however it ends (like the vehicle connection's lock, ``vehicles.connection_lock``):
a killed run leaves a folder that ``--resume`` or ``--force`` may take, and a live one is
never replaced under the run still writing it. Locking the folder, not a file in it,
writes nothing, so a refused ``--resume`` leaves the folder exactly as it found it.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path

from aqr_field.errors import ConfigError
from aqr_field.vehicles.connection_lock import command_line

__all__ = ["RunLock", "clear_run_folder", "lock_run_folder"]


class RunLock:
    """A held run-folder lock; ``release()`` (or the process ending) frees it."""

    def __init__(self, fd: int):
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    __del__ = release  # a lock dropped (its run over, however it ended) is freed


def _holder(run_dir: Path) -> str:
    """Who holds ``run_dir``'s flock: the pid and command line ``/proc/locks`` names."""
    st = os.stat(run_dir)
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        with open("/proc/locks") as f:
            pids = [line.split()[4] for line in f
                    if "FLOCK" in line and line.split()[5] == inode]
    except (OSError, IndexError):
        pids = []
    if not pids:
        return "another process"
    command = command_line(pids[0])
    return f"pid {pids[0]}" + (f": {command}" if command else "")


def lock_run_folder(run_dir: Path, refused: str) -> RunLock:
    """Hold ``run_dir``'s lock for this process; ``ConfigError`` (one line, ending in
    ``refused``) when another aqr-fly holds it."""
    fd = os.open(run_dir, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ConfigError(
            f"{run_dir}: a live run is writing there ({_holder(run_dir)}); {refused}"
        ) from None
    return RunLock(fd)


def clear_run_folder(run_dir: Path) -> None:
    """Delete a run folder's contents, the folder (and so its held lock) kept: ``--force``."""
    for entry in run_dir.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
