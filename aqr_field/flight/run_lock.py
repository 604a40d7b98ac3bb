"""One aqr-fly per run folder: a held lock file inside it while a run writes there.

An exclusive ``flock`` the kernel drops when the process ends, however it ends (like the
vehicle connection's lock, ``vehicles.connection_lock``), so a killed run leaves a folder
that ``--resume`` or ``--force`` may take, and a live one is never replaced under the run
still writing it. The lock lives in the folder itself: whoever can see the folder sees it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from pathlib import Path

from aqr_field.errors import ConfigError

__all__ = ["RUN_LOCK", "RunLock", "clear_run_folder", "lock_run_folder"]

RUN_LOCK = "run.lock"


class RunLock:
    """A held run-folder lock; ``release()`` (or the process ending) frees it."""

    def __init__(self, path: Path, fd: int):
        self.path = path
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    __del__ = release  # a lock dropped (its run over, however it ended) is freed


def _try_lock_file(path: Path, holder: str) -> RunLock | str:
    """An exclusive ``flock`` on ``path`` (created), written ``holder``; or, when another
    process holds it, the holder text that process wrote there."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        held_by = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        return held_by
    with contextlib.suppress(OSError):  # a full disk still takes the lock, unlabelled
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{holder}\n".encode(), 0)
    return RunLock(path, fd)


def lock_run_folder(run_dir: Path, refused: str) -> RunLock:
    """Hold ``run_dir``'s lock for this process; ``ConfigError`` (one line, ending in
    ``refused``) when another aqr-fly holds it."""
    lock = _try_lock_file(run_dir / RUN_LOCK, f"aqr-fly pid {os.getpid()}")
    if isinstance(lock, str):
        raise ConfigError(f"{run_dir}: a live run is writing there ({lock}); {refused}")
    return lock


def clear_run_folder(run_dir: Path) -> None:
    """Delete a run folder's contents but its (held) lock file: ``--force``."""
    for entry in run_dir.iterdir():
        if entry.name == RUN_LOCK:
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
