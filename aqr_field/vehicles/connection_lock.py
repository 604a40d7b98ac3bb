"""One aqr-fly per vehicle connection on a machine: a lock file per connection URL.

MAVSDK binds UDP ports with address reuse, so a second client listening on the same
port silently takes the vehicle's traffic (and with it the vehicle) from the first.
``lock_connection`` takes an exclusive ``flock`` on a file named after what the URL
binds or opens (a local port, a serial device, a remote address); the kernel drops it
when the process ends, however it ends, so a crashed run leaves no stale lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import tempfile
from pathlib import Path

from aqr_field.errors import VehicleError

__all__ = ["ConnectionLock", "connection_key", "lock_connection", "try_lock_file"]

LOCK_DIR_ENV = "AQR_FLY_LOCK_DIR"  # where the lock files live (default: the temp folder)
_LISTEN = re.compile(r"^(udpin|tcpin)://[^:/]*:(\d+)$")
_REMOTE = re.compile(r"^(udpout|tcpout)://([^:/]+):(\d+)$")
_SERIAL = re.compile(r"^serial(?:_flowcontrol)?://(.+):\d+$")


def connection_key(url: str) -> str:
    """What two URLs must share to fight over one vehicle: ``udp-port-14540``, ...

    Listening URLs conflict on their port whatever the local address (``0.0.0.0`` and
    ``127.0.0.1`` share a port under address reuse); serial URLs on their device,
    whatever the baud rate; outgoing ones on the remote address.
    """
    if m := _LISTEN.match(url):
        return f"{m.group(1)[:3]}-port-{m.group(2)}"
    if m := _REMOTE.match(url):
        return f"{m.group(1)[:3]}-to-{m.group(2)}-{m.group(3)}"
    if m := _SERIAL.match(url):
        return "serial-" + re.sub(r"[^A-Za-z0-9_.-]", "_", m.group(1).strip("/"))
    return "url-" + re.sub(r"[^A-Za-z0-9_.-]", "_", url)


class ConnectionLock:
    """A held lock; ``release()`` (or the process ending) frees it."""

    def __init__(self, path: Path, fd: int):
        self.path = path
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    __del__ = release  # a lock dropped (its run over, however it ended) is freed


def try_lock_file(path: Path, holder: str) -> ConnectionLock | str:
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
    return ConnectionLock(path, fd)


def lock_connection(url: str, who: str) -> ConnectionLock:
    """Take the lock for ``url`` for vehicle ``who``, or ``VehicleError`` naming the holder."""
    folder = Path(os.environ.get(LOCK_DIR_ENV) or Path(tempfile.gettempdir()) / "aqr-fly-locks")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{connection_key(url)}.lock"
    lock = try_lock_file(path, f"aqr-fly pid {os.getpid()} ({who})")
    if isinstance(lock, str):
        raise VehicleError(
            f"{who}: {url} is already in use by {lock} (lock {path}); one aqr-fly per "
            "vehicle: a second client on the same port would silently take the vehicle"
        )
    return lock
