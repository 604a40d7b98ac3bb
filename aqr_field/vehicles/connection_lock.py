"""One aqr-fly per vehicle connection on a machine: a lock per connection URL.

MAVSDK binds UDP ports with address reuse, so a second client listening on the same
port silently takes the vehicle's traffic (and with it the vehicle) from the first.
``lock_connection`` binds a Linux abstract-namespace socket named after what the URL
binds or opens (a local port, a serial device, a remote address). That name lives in
the kernel, not in a folder: every user, every ``TMPDIR`` and every container sharing
the machine's network namespace (which is what shares its UDP ports) sees the same
one, and the kernel drops it when the process ends, however it ends, so a crashed run
leaves no stale lock. A refused client names the holder from the socket's peer
credentials (its pid, user and command line).
"""

from __future__ import annotations

import errno
import hashlib
import pwd
import re
import socket
import struct

from aqr_field.errors import VehicleError

__all__ = ["ConnectionLock", "command_line", "connection_key", "lock_connection"]

LOCK_PREFIX = "aqr-fly/connection/"  # the abstract socket's name: this, then the key
_MAX_NAME = 100  # abstract socket names hold 107 bytes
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


def _address(key: str) -> str:
    name = LOCK_PREFIX + key
    if len(name) > _MAX_NAME:
        name = LOCK_PREFIX + hashlib.sha256(key.encode()).hexdigest()[:32]
    return "\0" + name


class ConnectionLock:
    """A held lock; ``release()`` (or the process ending) frees it."""

    def __init__(self, key: str, sock: socket.socket):
        self.key = key
        self._sock: socket.socket | None = sock

    def release(self) -> None:
        if self._sock is not None:
            self._sock.close()  # the name is free the moment the socket closes
            self._sock = None


def _holder(address: str) -> str:
    """Who holds ``address``: pid, user and command line from the listener's credentials."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.setblocking(False)
    try:
        probe.connect(address)
        pid, uid, _gid = struct.unpack(
            "3i", probe.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
        )
    except OSError:
        return "another process"
    finally:
        probe.close()
    try:
        user = pwd.getpwuid(uid).pw_name
    except KeyError:
        user = f"uid {uid}"
    command = command_line(pid)
    return f"pid {pid} (user {user}" + (f": {command})" if command else ")")


def command_line(pid: int | str) -> str:
    """A process's command line as a refusal names its holder ('' once it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read(300).replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def lock_connection(url: str, who: str) -> ConnectionLock:
    """Take the lock for ``url`` for vehicle ``who``, or ``VehicleError`` naming the holder."""
    key = connection_key(url)
    address = _address(key)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(address)
    except OSError as err:
        sock.close()
        if err.errno != errno.EADDRINUSE:
            raise VehicleError(f"{who}: cannot take the lock for {url}: {err}") from None
        raise VehicleError(
            f"{who}: {url} is already in use by {_holder(address)} (lock {key!r}); one "
            "aqr-fly per vehicle: a second client on the same port would silently take the "
            "vehicle. Nothing was sent to it"
        ) from None
    sock.listen(64)  # refused clients connect only to read the holder's credentials
    return ConnectionLock(key, sock)
