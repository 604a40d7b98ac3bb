"""The end-of-run summary: figures from the executor's records, as JSON and as a rich table.

Mean AQR follows SPEC: over every capture action of the run, a capture with no
positive in frame counting 0 (orbit frames are reported apart). Distance flown and
landing position come from the simulator's truth when there is one, else from the
filtered track.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import Any, Protocol

import numpy as np
from rich.table import Table

from aqr_field.flight.context import RunContext
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.mission import Mission

__all__ = ["summarise", "summary_table"]


def _mean(values: list[float]) -> float | None:
    """The mean to 4 places, or None for no values."""
    return round(float(np.mean(values)), 4) if values else None


class SummarySource(Protocol):
    """What the summary reads of a finished (or interrupted) run: ``MissionExecutor`` is one."""

    mission: Mission
    ctx: RunContext | None
    agents: dict[str, FlightAgent]
    interrupted: bool
    recovered_frames: int
    resume: bool
    route: str | None
    sim_start: float
    wall_start: float

    def _now(self) -> float: ...


def summarise(executor: SummarySource) -> dict:
    """The run's figures (JSON-ready)."""
    ctx = executor.ctx
    frames = list(ctx.frames.values())
    by_source = Counter(str(f.get("source")) for f in frames)
    capture_aqr = [float(f.get("aqr") or 0.0) for f in frames if f.get("source") == "capture"]
    orbit_aqr = [float(f.get("aqr") or 0.0) for f in frames if f.get("source") == "orbit"]
    fence = executor.mission.geofence_area()
    vehicles, faults = {}, Counter()
    for a in executor.agents.values():
        truth = getattr(a.vehicle, "truth", None)
        t = truth() if truth is not None else None
        end = t["enu"] if t else (*a.position, a.alt_rel_m)
        landed = (
            bool(t["on_ground"] and not t["armed"])
            if t
            else (a.state is not None and not a.state.in_air and not a.state.armed)
        )
        used = None
        if a.battery is not None and a.battery_start is not None:
            used = a.battery_start - a.battery.remaining_frac
        for f in a.faults:
            faults[f["kind"]] += 1
        if a.filter.rejected:
            faults["gps_rejected"] += a.filter.rejected
        if a.filter.resets:
            faults["filter_reset"] += a.filter.resets
        vehicles[a.name] = {
            "role": a.role,
            "phase": a.phase,
            "failsafe": a.failsafe,
            "landed": landed,
            "inside_fence": bool(fence.contains_enu(end[0], end[1])),
            "end_enu_m": [round(float(v), 2) for v in end],
            "distance_m": round(t["distance_m"] if t else a.distance_m, 1),
            "battery_used_frac": None if used is None else round(used, 4),
            "battery_left_frac": None if a.battery is None else round(a.battery.remaining_frac, 4),
            "gps_fixes_rejected": a.filter.rejected,
            "truth": t is not None,
        }
    # distinct positive plants in at least one frame with a positive box (labels' plant ids)
    framed = {int(p) for f in frames for p in f.get("positives") or []}
    positives = None
    if ctx.plants is not None and hasattr(ctx.plants, "positive"):
        positives = int(np.asarray(ctx.plants.positive).sum())
    detected = len(ctx.coordinator.detected)
    sim_s = executor._now() - executor.sim_start
    wall_s = time.monotonic() - executor.wall_start
    return {
        "mission": executor.mission.name,
        "route": executor.route or executor.mission.scout.route,
        "resumed": executor.resume,
        "interrupted": executor.interrupted,
        "scout_detector": any(
            hasattr(a.vehicle, "detect_positives")
            for a in executor.agents.values()
            if a.role in ("scout", "both")
        ),
        "detections": detected,
        "positives": positives,
        "detection_rate": None if not positives else round(detected / positives, 4),
        "frames": len(frames),
        "frames_by_source": dict(by_source),
        "capture_actions": len(capture_aqr),
        "mean_aqr": _mean(capture_aqr),
        "mean_orbit_aqr": _mean(orbit_aqr),
        "orbits": len(ctx.orbited),
        "positives_framed": len(framed),
        "positives_orbited": _positives_orbited(ctx, frames),
        "recovered_frames": executor.recovered_frames,
        "faults": dict(faults),
        "vehicles": vehicles,
        "sim_time_s": round(sim_s, 1),
        "wall_time_s": round(wall_s, 2),
        "sim_wall_ratio": round(sim_s / wall_s, 1) if wall_s > 0 else None,
    }


def _positives_orbited(ctx: RunContext, frames: list[dict]) -> int:
    """Orbited plants whose orbit frames' labels show a positive (the orbit count when no
    orbit frame is journalled with its plant)."""
    shown: dict[int, set] = {}
    for f in frames:
        if f.get("source") == "orbit" and f.get("plant") is not None:
            shown.setdefault(int(f["plant"]), set()).update(f.get("positives") or [])
    if not shown:
        return len(ctx.orbited)
    return sum(1 for p in ctx.orbited if shown.get(p))


def _fmt(v: Any, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if pct:
        return f"{v:.1%}"
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def summary_table(summary: dict):
    """A rich ``Table`` of the summary, for the end of ``fly`` / ``rehearse``."""

    table = Table(title=f"aqr-fly: {summary['mission']} ({summary['route']} route)")
    table.add_column("figure")
    table.add_column("value", justify="right")
    det = summary["detection_rate"]
    if not summary.get("scout_detector", True):
        table.add_row("detection rate", "- (the scout has no detector on a real vehicle yet)")
    else:
        table.add_row(
            "detection rate",
            "-" if det is None else f"{det:.1%} ({summary['detections']}/{summary['positives']})",
        )
    by = ", ".join(f"{k} {v}" for k, v in sorted(summary["frames_by_source"].items()))
    table.add_row("frames", f"{summary['frames']} ({by})" if by else "0")
    table.add_row("mean AQR (capture actions)", _fmt(summary["mean_aqr"]))
    table.add_row("mean AQR (orbit frames)", _fmt(summary["mean_orbit_aqr"]))
    table.add_row("orbits", str(summary["orbits"]))
    table.add_row(
        "positives framed / orbited",
        f"{summary['positives_framed']} / {summary['positives_orbited']}",
    )
    for name, v in summary["vehicles"].items():
        state = "landed" if v["landed"] else "NOT LANDED"
        fence = "inside fence" if v["inside_fence"] else "OUTSIDE FENCE"
        fs = f", failsafe {v['failsafe']}" if v["failsafe"] else ""
        table.add_row(
            f"{name} ({v['role']})",
            f"{state}, {fence}{fs}; {v['distance_m']:.0f} m flown, battery used "
            f"{_fmt(v['battery_used_frac'], pct=True)}, left "
            f"{_fmt(v['battery_left_frac'], pct=True)}",
        )
    faults = ", ".join(f"{k} x{n}" for k, n in sorted(summary["faults"].items())) or "none"
    table.add_row("faults met", faults)
    ratio = summary["sim_wall_ratio"]
    table.add_row(
        "simulated / wall time",
        f"{summary['sim_time_s']:.0f} s / {summary['wall_time_s']:.1f} s"
        + (f" = {ratio:.0f}x" if ratio else ""),
    )
    return table
