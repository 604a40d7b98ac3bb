"""The run's records on disk: an append-only event journal and the telemetry CSV.

The journal is JSON lines, one event per line, each flushed and fsynced before the
executor moves on, so after a crash or a SIGKILL it holds every event that happened
up to the last whole line (a torn last line is ignored on reading). ``--resume``
replays it (``ResumeState``) to know which scout steps, capture steps, orbits and
frames are already done.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aqr_field.errors import ConfigError
from aqr_field.policy.capture_net import CAPTURE

__all__ = [
    "JOURNAL",
    "TELEMETRY",
    "Journal",
    "ResumeState",
    "TelemetryCsv",
    "last_battery",
    "read_journal",
    "segment_totals",
]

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


# Held on disk beside the journal while a run writes (``journal.jsonl.reserve``) and given
# back when the disk fills: what the end of a run needs (the return's and landing's
# events, ``run_end`` with the summary, ``summary.json``: under 20 KiB on the demo) still
# fits after frames and telemetry have filled the disk.
RESERVE_BYTES = 64 * 1024


class Journal:
    """Append events to ``path``; every ``write`` is durable when it returns.

    A write the disk refuses (full, failing) never raises into the flight: the
    journal cuts the half-written line back off, counts the event in ``failed`` and
    keeps ``last_error``, and the flight's failsafes go on (a journal must not be
    the reason a drone stays in the air). A full disk (ENOSPC) first gives back the
    journal's reserve (``RESERVE_BYTES``, held from the start) and sets ``disk_full``:
    the other writers then stop (telemetry, frames), so the rest of the run's events fit.
    """

    def __init__(self, path: str | os.PathLike, reserve_bytes: int = RESERVE_BYTES):
        self.path = Path(path)
        _cut_torn_tail(self.path)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._size = os.fstat(self._fd).st_size
        self.count = 0
        self.failed = 0
        self.last_error: str | None = None
        self.disk_full = False
        self.reserve = self.path.with_name(self.path.name + ".reserve")
        try:  # a killed run's reserve is taken over as it is
            fd = os.open(self.reserve, os.O_WRONLY | os.O_CREAT, 0o644)
            try:
                os.posix_fallocate(fd, 0, reserve_bytes)
            finally:
                os.close(fd)
        except OSError as err:  # the disk is already full: nothing held back
            self._give_back(err)

    def _give_back(self, err: OSError) -> bool:
        """The disk refused a write: on ENOSPC the reserve is freed (True the first time)."""
        if err.errno != errno.ENOSPC:
            return False
        self.disk_full = True
        try:
            self.reserve.unlink()
        except OSError:
            return False
        return True

    def write(self, ev: str, **data: Any) -> dict:
        """Record event ``ev`` with its fields; returns the record (written or counted failed)."""
        record = {"ev": ev, **_plain(data)}
        line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
        for _ in range(2):  # a second try once a full disk gave the reserve back
            try:
                view = memoryview(line)
                while view:
                    view = view[os.write(self._fd, view) :]
                os.fsync(self._fd)
            except OSError as err:
                with contextlib.suppress(OSError):
                    os.ftruncate(self._fd, self._size)
                if self._give_back(err):
                    continue
                self.failed += 1
                self.last_error = f"{type(err).__name__}: {err}"
                return record
            self._size += len(line)
            self.count += 1
            return record
        return record

    def close(self) -> None:
        """Close the journal and free its reserve: what is written after the run's end
        (``summary.json``, the report) takes the space."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        with contextlib.suppress(OSError):
            self.reserve.unlink()


def read_journal(path: str | os.PathLike) -> list[dict]:
    """Every whole event in a journal; a torn last line (killed mid-write) is dropped."""
    events = []
    with open(path, "rb") as fh:
        for raw in fh:
            if not raw.endswith(b"\n"):
                break
            try:
                events.append(json.loads(raw))
            except (json.JSONDecodeError, RecursionError):
                break
    return events


@dataclass
class ResumeState:
    """What a journal says is done, per vehicle and for the run."""

    scout_steps_done: int = 0
    route_start: tuple[int, int] | None = None
    detected: set[int] = field(default_factory=set)
    # the scout's detections (oracle plant ids, or the camera's mapped positions) and
    # visited cells in journal order: replayed, they give the coordinator the state (and
    # the region) it had when the run was killed
    scout_log: list[tuple[str, list | None, list]] = field(default_factory=list)
    # the scout camera's positives by run id (``flight.plant_ids``): as first mapped, or as
    # the map's last ``map_refined`` left them (the scout's route flown)
    mapped: dict[int, dict] = field(default_factory=dict)
    # the scout camera's map in journal order: ("frame", its ground points) per merged
    # frame (``map_frame``), ("refine", None) per ``map_refined``: replayed, the same map
    map_log: list[tuple[str, dict | None]] = field(default_factory=list)
    max_plant_id: int = -1  # the largest plant id any event named (-1: none)
    capture_steps_done: int = 0
    capture_sub_cell: tuple[int, int] | None = None
    captured_sub_cells: set[tuple[int, int]] = field(default_factory=set)
    region: dict | None = None
    handover_waited_s: float = 0.0  # of the DQN's handover wait, before the run stopped
    orbited: set[int] = field(default_factory=set)
    visited: set[int] = field(default_factory=set)  # the capture planner's visits done
    # per capture drone, the planner's visit it had started and not finished (its
    # ``visit_start`` event): a resumed drone flies the rest of it first
    open_visits: dict[str, dict] = field(default_factory=dict)
    frames: dict[str, dict] = field(default_factory=dict)
    phases_done: set[str] = field(default_factory=set)
    finished: bool = False
    resumes: int = 0

    @classmethod
    def from_events(cls, events: Iterable[dict]) -> ResumeState:
        """The state after ``events``; ``ConfigError`` names the first malformed one (a
        journal edited or written by something else cannot be resumed from)."""
        s = cls()
        for number, e in enumerate(events, start=1):
            if not isinstance(e, dict) or not isinstance(e.get("ev"), str):
                raise ConfigError(f"{JOURNAL}: event {number} is not an object with an 'ev' "
                                  "name; this run cannot be resumed")
            try:
                s._apply(e)
            except (KeyError, TypeError, ValueError, IndexError, OverflowError) as err:
                why = f"{err.args[0]!r} missing" if isinstance(err, KeyError) else str(err)
                raise ConfigError(f"{JOURNAL}: event {number} ({e['ev']}) is malformed: "
                                  f"{why[:120]}; this run cannot be resumed") from None
        return s

    def _apply(self, e: dict) -> None:
        """Fold one event into the state."""
        s, ev = self, e["ev"]
        if ev == "route":
            s.route_start = (int(e["start"][0]), int(e["start"][1]))
        elif ev == "scout_step":
            s.scout_steps_done = max(s.scout_steps_done, int(e["index"]) + 1)
            s.scout_log.append(("visit", e.get("planned"), []))
        elif ev == "detection":
            s.detected.update(int(p) for p in e["plants"])
            s.scout_log.append(("detection", e.get("cell"), [int(p) for p in e["plants"]]))
        elif ev in ("mapped", "map_refined"):
            plants = [s._mapped_plant(plant) for plant in e["plants"]]
            if ev == "map_refined":  # the whole map's positives, re-solved: they replace it
                s.mapped.clear()
                s.map_log.append(("refine", None))
            else:
                s.scout_log.append(("mapped", None, [p["enu"] for p in plants]))
            s.mapped.update((p["id"], p) for p in plants)
        elif ev == "map_frame":
            s.map_log.append(("frame", _map_frame_points(e["points"])))
        elif ev == "capture_step":
            s.capture_steps_done = max(s.capture_steps_done, int(e["step"]) + 1)
            s.capture_sub_cell = (int(e["sub_cell"][0]), int(e["sub_cell"][1]))
            if e.get("action") == CAPTURE:
                s.captured_sub_cells.add(s.capture_sub_cell)
        elif ev == "region":
            s.region = e
        elif ev == "handover_wait":
            s.handover_waited_s = max(s.handover_waited_s, float(e["elapsed_s"]))
        elif ev == "orbit_done":
            s.orbited.add(s._plant(e["plant"]))
        elif ev == "visit_start":
            s.open_visits[str(e["vehicle"])] = {**e, "plant": s._plant(e["plant"])}
        elif ev == "visit_done":
            s.visited.add(s._plant(e["plant"]))
            s.open_visits.pop(str(e["vehicle"]), None)
        elif ev == "frame":
            s.frames[str(e["frame_id"])] = e
            if e.get("plant") is not None:
                s._plant(e["plant"])
        elif ev == "phase_done":
            s.phases_done.add(str(e["phase"]))
        elif ev == "run_end":
            s.finished = True
        elif ev == "resume":
            s.resumes += 1

    def _plant(self, plant_id: Any) -> int:
        """A plant id an event names, counted in ``max_plant_id``."""
        plant_id = int(plant_id)
        self.max_plant_id = max(self.max_plant_id, plant_id)
        return plant_id

    def _mapped_plant(self, plant: dict) -> dict:
        """One plant of a ``mapped`` or ``map_refined`` event, checked."""
        east, north = (float(v) for v in plant["enu"])
        if plant["class"] not in ("healthy", "diseased", "dead"):
            raise ValueError(f"unknown class {plant['class']!r}")
        return {**plant, "id": self._plant(plant["id"]), "enu": [east, north],
                "confidence": float(plant["confidence"])}


MAP_FRAME_KEYS = ("east", "north", "class_id", "confidence", "sigma_m", "cut")


def _map_frame_points(points: dict) -> dict:
    """A ``map_frame`` event's ground points, checked: one value per point in every list,
    finite numbers, known classes."""
    n = len(points["east"])
    for key in MAP_FRAME_KEYS:
        if not isinstance(points[key], list) or len(points[key]) != n:
            raise ValueError(f"points.{key}: not a list of {n} values")
    numbers = [float(v) for key in ("east", "north", "confidence", "sigma_m")
               for v in points[key]] + [float(points["time_s"])]
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError("a point that is not finite")
    if any(int(c) not in (0, 1, 2) for c in points["class_id"]):
        raise ValueError("a class id outside 0..2")
    return {**{key: points[key] for key in MAP_FRAME_KEYS}, "time_s": float(points["time_s"])}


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
    "segment",  # 0 for the first flight of a run, then 1, 2... for each --resume
)


class TelemetryCsv:
    """One row per vehicle per sample, appended whole (a row the disk refuses is cut back
    off and counted in ``failed``, never raised); fsynced at close.

    After the first ENOSPC, or once ``paused()`` says so (the journal's ``disk_full``),
    rows are counted in ``skipped`` and not written: the space left is the journal's.
    """

    def __init__(self, path: str | os.PathLike, segment: int = 0):
        self.path = Path(path)
        self.segment = segment
        self.failed = 0
        self.skipped = 0
        self.paused: Callable[[], bool] = lambda: False
        self._stopped = False
        _cut_torn_tail(self.path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._size = os.fstat(self._fd).st_size
        if new:
            self._append(TELEMETRY_COLUMNS)

    def _append(self, cells: Iterable[Any]) -> None:
        if self._stopped or self.paused():
            self.skipped += 1
            return
        text = io.StringIO()
        csv.writer(text).writerow(cells)
        data = text.getvalue().encode()
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self._fd, view) :]
        except OSError as err:
            self.failed += 1
            self._stopped = err.errno == errno.ENOSPC
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size)
            return
        self._size += len(data)

    def row(self, **values: Any) -> None:
        out = []
        values = {**values, "segment": self.segment}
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
        self._append(out)

    def close(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None


def last_battery(path: str | os.PathLike) -> dict[str, float]:
    """Each vehicle's last reported charge in a telemetry CSV (a killed run's, at the kill):
    a simulated drone resumes with it, as a real one would (a pack does not recharge
    while the ground software restarts)."""
    path = Path(path)
    out: dict[str, float] = {}
    if not path.exists():
        return out
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            with contextlib.suppress(KeyError, TypeError, ValueError):
                frac = float(r["battery_frac"])
                if math.isfinite(frac):
                    out[str(r["vehicle"])] = min(max(frac, 0.0), 1.0)
    return out


def segment_totals(path: str | os.PathLike, before: int) -> list[dict]:
    """Per earlier segment (``segment < before``) of a telemetry CSV: its simulated time
    and, per vehicle, the distance flown (true track where known, else filtered;
    airborne rows only) and the battery used, so a resumed run's summary covers them.
    """
    path = Path(path)
    if before <= 0 or not path.exists():
        return []
    rows: dict[int, dict[str, list[dict]]] = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            try:
                seg = int(r.get("segment") or 0)
            except ValueError:
                continue
            if seg < before:
                rows.setdefault(seg, {}).setdefault(r["vehicle"], []).append(r)
    out = []
    for seg in sorted(rows):
        times, vehicles = [], {}
        for name, track in rows[seg].items():
            times += [float(r["time_s"]) for r in track]
            distance, last = 0.0, None
            for r in track:
                e = r["true_e_m"] or r["filt_e_m"]
                n = r["true_n_m"] or r["filt_n_m"]
                here = (float(e), float(n)) if e and n else None
                if here and last and r["in_air"] == "True":
                    distance += math.hypot(here[0] - last[0], here[1] - last[1])
                last = here or last
            charge = [float(r["battery_frac"]) for r in track if r["battery_frac"]]
            used = max(charge[0] - charge[-1], 0.0) if charge else 0.0
            vehicles[name] = {"distance_m": distance, "battery_used_frac": used}
        out.append({"segment": seg, "sim_time_s": max(times) - min(times), "vehicles": vehicles})
    return out
