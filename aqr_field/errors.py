"""Errors a user can cause, each carrying one clear line; the CLI prints it and exits 2."""

from __future__ import annotations


class AqrError(Exception):
    """Base of every user-facing error. ``str(err)`` is the one line shown to the user."""


class MissionError(AqrError):
    """A mission file is unreadable or invalid. ``problems`` holds one line per problem."""

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))


class PolicyError(AqrError):
    """A Q-table or capture network is malformed."""


class PackageError(AqrError):
    """A policy package is tampered, malformed or unsigned when a signature is required."""


class DatasetError(AqrError):
    """A dataset folder is inconsistent or malformed."""


class CameraError(AqrError):
    """A scout frame source could not be opened."""


class ConfigError(AqrError):
    """A training configuration or CLI flag is invalid."""


class DetectorError(AqrError):
    """A detector model is unreadable, has the wrong output layout or no positive class."""


class VehicleError(AqrError):
    """A vehicle could not be reached or refused what it was asked."""


class CommandRejected(VehicleError):
    """The autopilot answered a command with a refusal."""


class CommandTimeout(VehicleError):
    """The autopilot did not answer a command in time."""


class LinkLost(VehicleError):
    """Telemetry stopped arriving for longer than the link-loss timeout."""
