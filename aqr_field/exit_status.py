"""The exit statuses of ``aqr-fly``: what a script or a field crew can tell from the code alone."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["ExitStatus", "exit_status_of"]

# a vehicle's last phase when its part of the mission was flown to its end
_FINISHED_PHASES = ("landed", "done")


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


def exit_status_of(summary: dict) -> ExitStatus:
    """The exit status of a flown run from its summary (``flight.run_summary``).

    Worst first: a drone not known landed; Ctrl-C; any drone that ended early (a
    failsafe of aqr-fly's or the autopilot's, an abort, a landing outside the fence) or an
    error the run carried on through (a camera that died); a full disk; else completed.
    """
    vehicles = summary["vehicles"].values()
    if not all(v["landed"] for v in vehicles):
        return ExitStatus.NOT_LANDED
    if summary.get("interrupted"):
        return ExitStatus.INTERRUPTED
    if any(v["failsafe"] is not None or v["phase"] not in _FINISHED_PHASES
           or not v["inside_fence"] for v in vehicles) or summary.get("errors"):
        return ExitStatus.ABORTED_LANDED
    if summary.get("disk_full"):
        return ExitStatus.DISK_FULL
    return ExitStatus.COMPLETED
