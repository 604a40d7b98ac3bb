"""One aqr-fly per run folder: a held lock file inside it while a run writes there.

The same idea as the vehicle connection's lock (``vehicles.connection_lock``): an
exclusive ``flock`` the kernel drops when the process ends, however it ends, so a
killed run leaves a folder that ``--resume`` or ``--force`` may take, and a live one
is never replaced under the run still writing it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from aqr_field.errors import ConfigError
from aqr_field.vehicles.connection_lock import ConnectionLock, try_lock_file

__all__ = ["RUN_LOCK", "clear_run_folder", "lock_run_folder"]

RUN_LOCK = "run.lock"


def lock_run_folder(run_dir: Path, refused: str) -> ConnectionLock:
    """Hold ``run_dir``'s lock for this process; ``ConfigError`` (one line, ending in
    ``refused``) when another aqr-fly holds it."""
    lock = try_lock_file(run_dir / RUN_LOCK, f"aqr-fly pid {os.getpid()}")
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
