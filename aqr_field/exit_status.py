"""The exit statuses of ``aqr-fly``: what a script or a field crew can tell from the code alone."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["ExitStatus"]


class ExitStatus(IntEnum):
    """One code per outcome a caller must tell apart (documented in docs/vehicles.md)."""

    COMPLETED = 0
    """The mission was flown to its end and every drone is known landed."""
    BAD_INPUT = 2
    """Refused before anything was armed: bad input, a refused vehicle, a missing extra."""
    ABORTED_LANDED = 3
    """Ended early (failsafe, autopilot, operator, error), every drone known landed."""
    NOT_LANDED = 4
    """At least one drone is not known to be on the ground: check the field at once."""
    DISK_FULL = 5
    """Every drone landed, but the run folder is incomplete: the disk filled up."""
    INTERRUPTED = 130
    """Ctrl-C and every drone known landed (the shell's code for SIGINT)."""
