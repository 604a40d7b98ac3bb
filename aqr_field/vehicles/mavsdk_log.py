"""MAVSDK's own log lines, counted by kind: one console line per kind, the counts to the journal.

The C++ library logs from its own threads, and in an outage it repeats itself (48
``Sending message failed`` lines in one 15 s freeze of PX4 SITL). Every line is
counted under its kind (the text with numbers masked); the first line of each
warning or error kind reaches the console through the ``mavsdk`` logger, later ones
only the count. The executor journals ``snapshot()`` at the end of a run.
"""

from __future__ import annotations

import logging
import re
import threading

from mavsdk.logging import LogLevel, log_subscribe

__all__ = ["LogTally", "TALLY", "log_kind", "route_mavsdk_logs"]

_NUMBER = re.compile(r"\d+(?:\.\d+)*")  # 12, 0.52 and 127.0.0.1 alike
log = logging.getLogger("mavsdk")


def log_kind(message: str) -> str:
    """The kind of a log line: its text with every number masked (``port #``)."""
    return _NUMBER.sub("#", message.strip())


class LogTally:
    """Log lines counted by (level, kind); thread-safe (MAVSDK calls from its threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._kinds: dict[tuple[str, str], dict] = {}

    def record(self, level: str, message: str) -> bool:
        """Count one line; True if it is the first of its kind."""
        key = (level, log_kind(message))
        with self._lock:
            entry = self._kinds.get(key)
            if entry is None:
                self._kinds[key] = {"level": level, "kind": key[1], "first": message, "count": 1}
                return True
            entry["count"] += 1
            return False

    def snapshot(self) -> list[dict]:
        """Every kind seen so far, most frequent first: ``{level, kind, first, count}``."""
        with self._lock:
            entries = [dict(e) for e in self._kinds.values()]
        return sorted(entries, key=lambda e: -e["count"])


TALLY = LogTally()
_routed = False


def route_mavsdk_logs() -> None:
    """Send the C++ library's log lines to ``TALLY`` and the ``mavsdk`` logger, not stdout."""
    global _routed
    if _routed:
        return
    levels = {
        LogLevel.DEBUG: logging.DEBUG,
        LogLevel.INFO: logging.INFO,
        LogLevel.WARN: logging.WARNING,
        LogLevel.ERROR: logging.ERROR,
    }

    def handler(level, message, _file, _line) -> bool:
        py_level = levels.get(level, logging.INFO)
        first = TALLY.record(logging.getLevelName(py_level).lower(), message)
        if first and py_level >= logging.WARNING:
            log.log(py_level, "mavsdk: %s (repeats are counted in the journal)", message)
        else:
            log.debug("%s", message)
        return True  # suppress MAVSDK's own printing

    log_subscribe(handler)
    _routed = True
