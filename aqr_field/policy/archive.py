"""Reading untrusted files and zip archives (packages, npz weights, keys) within limits.

Nothing is ever extracted to disk. Before a byte is decompressed, every entry's name
is checked (no absolute paths, ``..``, backslashes, drive letters, directories,
symlinks or duplicates: zip-slip) and its declared size is capped per member and in
total (zip bombs); the read itself is bounded too, since declared sizes can lie.
"""

from __future__ import annotations

import io
import os
import stat
import zipfile
import zlib

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import AqrError

__all__ = ["check_member_name", "read_limited", "read_members"]

_ALLOWED_COMPRESSION = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)


def read_limited(
    path: str | os.PathLike, limit: int, label: str, error: type[AqrError]
) -> bytes:
    """The bytes of a regular file no larger than ``limit``; ``error`` naming ``label``
    otherwise (a device or FIFO is refused, never read)."""
    try:
        return read_bounded(path, limit)
    except FileRefused as err:
        raise error(f"{label}: {err}; refusing") from None
    except OSError as err:
        raise error(f"{label}: cannot read ({err.strerror or err})") from None


def check_member_name(name: str) -> str | None:
    """Why ``name`` is unsafe as an archive member, or None if it is a plain relative file."""
    if not name:
        return "has an empty name"
    if any(ord(ch) < 32 for ch in name):
        return "has control characters in its name"
    if "\\" in name:
        return "uses a backslash path (would escape the archive root on Windows)"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return "has an absolute path (outside the archive root)"
    parts = name.split("/")
    if ".." in parts:
        return "climbs out of the archive root with '..'"
    if name.endswith("/") or any(part in ("", ".") for part in parts):
        return "is a directory or a non-canonical path"
    return None


def read_members(
    data: bytes,
    *,
    label: str,
    error: type[AqrError],
    max_members: int,
    max_member_bytes: int,
    max_total_bytes: int,
) -> dict[str, bytes]:
    """All members of the zip archive ``data`` as ``{name: bytes}``, in archive order.

    Raises ``error`` (one line, prefixed with ``label``) for a truncated or non-zip
    file, an unsafe name, a duplicate, an encrypted or oddly compressed entry, a
    symlink, too many entries, an oversized entry, or a corrupt (CRC) entry.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        if data.startswith(b"PK"):
            raise error(f"{label}: truncated or damaged zip archive") from None
        raise error(f"{label}: not a zip archive") from None
    except (OSError, EOFError, ValueError) as err:
        raise error(f"{label}: unreadable zip archive ({err})") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > max_members:
            raise error(f"{label}: {len(infos)} entries, more than the {max_members} allowed")
        seen: set[str] = set()
        total = 0
        for info in infos:
            name = info.filename
            why = check_member_name(name)
            if why:
                raise error(f"{label}: member {name!r} {why}; refusing")
            if name in seen:
                raise error(f"{label}: member {name!r} appears twice; refusing")
            seen.add(name)
            if stat.S_ISLNK(info.external_attr >> 16):
                raise error(f"{label}: member {name!r} is a symlink; refusing")
            if info.flag_bits & 0x1:
                raise error(f"{label}: member {name!r} is encrypted; refusing")
            if info.compress_type not in _ALLOWED_COMPRESSION:
                raise error(
                    f"{label}: member {name!r} uses compression method "
                    f"{info.compress_type}; only stored and deflated are read"
                )
            if info.file_size > max_member_bytes:
                raise error(
                    f"{label}: member {name!r} unpacks to {info.file_size} bytes, over the "
                    f"{max_member_bytes}-byte limit; refusing"
                )
            total += info.file_size
            if total > max_total_bytes:
                raise error(
                    f"{label}: members unpack to more than {max_total_bytes} bytes in total; "
                    "refusing"
                )
        members: dict[str, bytes] = {}
        for info in infos:
            try:
                with zf.open(info) as fh:
                    raw = fh.read(max_member_bytes + 1)
            except zipfile.BadZipFile as err:
                raise error(f"{label}: member {info.filename!r} is corrupt ({err})") from None
            except (zlib.error, EOFError, OSError, ValueError):
                raise error(
                    f"{label}: member {info.filename!r} is corrupt (damaged compressed data)"
                ) from None
            if len(raw) > max_member_bytes or len(raw) != info.file_size:
                raise error(
                    f"{label}: member {info.filename!r} does not unpack to its declared "
                    f"{info.file_size} bytes; refusing"
                )
            members[info.filename] = raw
    return members
