"""The run's records on disk: an append-only event journal and the telemetry CSV.

The journal is JSON lines, one event per line, each flushed and fsynced before the
executor moves on, so after a crash or a SIGKILL it holds every event that happened
up to the last whole line (a torn last line is ignored on reading). ``--resume``
replays it (``ResumeState``) to know which scout steps, capture steps, orbits and
frames are already done.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aqr_field.policy.capture_net import CAPTURE

__all__ = ["JOURNAL", "TELEMETRY", "Journal", "ResumeState", "TelemetryCsv", "read_journal"]

JOURNAL = "journal.jsonl"
TELEMETRY = "telemetry.csv"


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()  # numpy scalar
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _cut_torn_tail(path: Path) -> None:
    """Drop a last line a kill left half written, or the next append would join it."""
    if not path.exists():
        return
    raw = path.read_bytes()
    if raw and not raw.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(raw.rfind(b"\n") + 1)
            fh.flush()
            os.fsync(fh.fileno())


class Journal:
    """Append events to ``path``; every ``write`` is durable when it returns."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        _cut_torn_tail(self.path)
        self._fh = open(self.path, "ab")  # noqa: SIM115 - held open for the run
        self.count = 0

    def write(self, ev: str, **data: Any) -> dict:
        """Record event ``ev`` with its fields; returns the record written."""
        record = {"ev": ev, **_plain(data)}
        self._fh.write((json.dumps(record, separators=(",", ":")) + "\n").encode())
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.count += 1
        return record

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def read_journal(path: str | os.PathLike) -> list[dict]:
    """Every whole event in a journal; a torn last line (killed mid-write) is dropped."""
    events = []
    with open(path, "rb") as fh:
        for raw in fh:
            if not raw.endswith(b"\n"):
                break
            try:
                events.append(json.loads(raw))
            except json.JSONDecodeError:
                break
    return events


@dataclass
class ResumeState:
    """What a journal says is done, per vehicle and for the run."""

    scout_steps_done: int = 0
    route_start: tuple[int, int] | None = None
    detected: set[int] = field(default_factory=set)
    detections: list[tuple[list | None, list[int]]] = field(default_factory=list)
    mapped: list[dict] = field(default_factory=list)  # positives the scout's camera mapped
    capture_steps_done: int = 0
    capture_sub_cell: tuple[int, int] | None = None
    captured_sub_cells: set[tuple[int, int]] = field(default_factory=set)
    region: dict | None = None
    orbited: set[int] = field(default_factory=set)
    frames: dict[str, dict] = field(default_factory=dict)
    phases_done: set[str] = field(default_factory=set)
    finished: bool = False
    resumes: int = 0

    @classmethod
    def from_events(cls, events: Iterable[dict]) -> ResumeState:
        s = cls()
        for e in events:
            ev = e.get("ev")
            if ev == "route":
                s.route_start = (int(e["start"][0]), int(e["start"][1]))
            elif ev == "scout_step":
                s.scout_steps_done = max(s.scout_steps_done, int(e["index"]) + 1)
            elif ev == "detection":
                s.detected.update(int(p) for p in e["plants"])
                s.detections.append((e.get("cell"), [int(p) for p in e["plants"]]))
            elif ev == "mapped":
                s.mapped.extend(e["plants"])
            elif ev == "capture_step":
                s.capture_steps_done = max(s.capture_steps_done, int(e["step"]) + 1)
                s.capture_sub_cell = (int(e["sub_cell"][0]), int(e["sub_cell"][1]))
                if e.get("action") == CAPTURE:
                    s.captured_sub_cells.add(s.capture_sub_cell)
            elif ev == "region":
                s.region = e
            elif ev == "orbit_done":
                s.orbited.add(int(e["plant"]))
            elif ev == "frame":
                s.frames[str(e["frame_id"])] = e
            elif ev == "phase_done":
                s.phases_done.add(str(e["phase"]))
            elif ev == "run_end":
                s.finished = True
            elif ev == "resume":
                s.resumes += 1
        return s


TELEMETRY_COLUMNS = (
    "time_s",
    "vehicle",
    "mode",
    "armed",
    "in_air",
    "lat",
    "lon",
    "alt_rel_m",
    "gps_e_m",
    "gps_n_m",
    "filt_e_m",
    "filt_n_m",
    "filt_sigma_m",
    "true_e_m",
    "true_n_m",
    "cell",
    "battery_frac",
    "wind_e_m_s",
    "wind_n_m_s",
    "phase",
)


class TelemetryCsv:
    """One row per vehicle per sample; flushed every row, fsynced at close."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        _cut_torn_tail(self.path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh = open(self.path, "a", newline="")  # noqa: SIM115 - held open for the run
        self._w = csv.writer(self._fh)
        if new:
            self._w.writerow(TELEMETRY_COLUMNS)

    def row(self, **values: Any) -> None:
        out = []
        for c in TELEMETRY_COLUMNS:
            v = values.get(c, "")
            if isinstance(v, float):
                v = (
                    ""
                    if not math.isfinite(v)
                    else f"{v:.6f}"
                    if c in ("lat", "lon")
                    else f"{v:.3f}"
                )
            out.append(v)
        self._w.writerow(out)
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
