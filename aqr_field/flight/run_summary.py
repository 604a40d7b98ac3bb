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
from rich.markup import escape
from rich.table import Table

from aqr_field.flight.context import RunContext
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.mission import Mission
from aqr_field.perception.scoring import match_radius, score_map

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
    files_not_written: list[str]
    resume: bool
    route: str | None
    sim_start: float
    wall_start: float
    earlier_segments: list[dict]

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
        # without the sim's truth, the autopilot's own last fix: never the filter's estimate
        end = t["enu"] if t else (*(a.last_gps_enu or a.position), a.alt_rel_m)
        landed = (
            bool(t["on_ground"] and not t["armed"])
            if t
            else (a.state is not None and not a.state.in_air and not a.state.armed)
        )
        used = a.battery_used_frac
        earlier = [seg["vehicles"].get(a.name, {}) for seg in executor.earlier_segments]
        distance = (t["distance_m"] if t else a.distance_m) + sum(
            e.get("distance_m", 0.0) for e in earlier
        )
        if used is not None:
            used += sum(e.get("battery_used_frac", 0.0) for e in earlier)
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
            "escalation": a.escalation,
            "landed": landed,
            "inside_fence": bool(fence.contains_enu(end[0], end[1])),
            "end_enu_m": [round(float(v), 2) for v in end],
            "distance_m": round(distance, 1),
            "battery_used_frac": None if used is None else round(used, 4),
            "battery_left_frac": None if a.battery is None else round(a.battery.remaining_frac, 4),
            "gps_fixes_rejected": a.filter.rejected,
            "truth": t is not None,
        }
    # distinct positive plants in at least one frame with a positive box (labels' plant ids)
    framed = {int(p) for f in frames for p in f.get("positives") or []}
    positives = None
    perception = _perception(executor.mission, ctx)
    if ctx.plants is not None and hasattr(ctx.plants, "positive"):
        positives = int(np.asarray(ctx.plants.positive).sum())
    if executor.mission.scout.detector == "oracle":
        detected = len(ctx.coordinator.detected)
    else:  # pixels: the mapped positives that match a true one (none known on a real field)
        detected = (perception.get("truth") or {}).get("matched", 0)
    segment_s = executor._now() - executor.sim_start
    sim_s = segment_s + sum(seg["sim_time_s"] for seg in executor.earlier_segments)
    wall_s = time.monotonic() - executor.wall_start
    telemetry = getattr(executor, "_telemetry", None)  # None: stopped before preflight
    rows_lost = 0 if telemetry is None else telemetry.failed + telemetry.skipped
    return {
        "mission": executor.mission.name,
        "route": executor.route or executor.mission.scout.route,
        "resumed": executor.resume,
        "interrupted": executor.interrupted,
        "scout_detector": executor.mission.scout.detector == "model"
        or any(
            hasattr(a.vehicle, "detect_positives")
            for a in executor.agents.values()
            if a.role in ("scout", "both")
        ),
        "detections": detected,
        "positives": positives,
        "detection_rate": None if not positives else round(detected / positives, 4),
        "perception": perception,
        # what went wrong without ending the flight (the operator must see it: not exit 0)
        "errors": [f"scout {what}: {perception[key]}" for what, key in
                   (("camera", "camera_error"), ("sensor", "sensor_error")) if perception.get(key)],
        "frames": len(frames),
        "frames_by_source": dict(by_source),
        "frames_dropped": ctx.frames_dropped,
        "journal_write_failures": ctx.journal.failed,
        # the run folder is incomplete: the disk filled up (ExitStatus.DISK_FULL)
        "disk_full": bool(ctx.journal.disk_full or ctx.frames_dropped or rows_lost
                          or executor.files_not_written),
        "telemetry_rows_lost": rows_lost,
        "files_not_written": list(executor.files_not_written),
        "capture_actions": len(capture_aqr),
        "mean_aqr": _mean(capture_aqr),
        "mean_orbit_aqr": _mean(orbit_aqr),
        "orbits": len(ctx.orbited),
        "positives_framed": len(framed),
        "positives_orbited": _positives_orbited(ctx, frames),
        "recovered_frames": executor.recovered_frames,
        "faults": dict(faults),
        "vehicles": vehicles,
        "sim_time_s": round(sim_s, 1),  # every segment of a resumed run
        "segments": len(executor.earlier_segments) + 1,
        "wall_time_s": round(wall_s, 2),  # this segment only
        "sim_wall_ratio": round(segment_s / wall_s, 1) if wall_s > 0 else None,
    }


def _perception(mission: Mission, ctx: RunContext) -> dict:
    """What the scout mapped, and in simulation how it scores against the truth."""
    out = {"detector": mission.scout.detector, **ctx.perception}
    out["mapped_plants"] = len(ctx.detections)
    out["mapped_positives"] = len(ctx.detections.positives())
    seen = ctx.detections.gcp_sightings
    out["anchored_to"] = (f"{len(seen)} ground control points ({sum(seen.values())} sightings)"
                          if seen else f"{mission.gps.kind} GPS (the flight-mean pose)")
    plants = ctx.plants
    if plants is not None and hasattr(plants, "positive"):
        pos = np.asarray(plants.positive)
        truth = np.column_stack([np.asarray(plants.x_m)[pos], np.asarray(plants.y_m)[pos]])
        mapped = ctx.detections.positions(positive_only=True)
        out["truth"] = score_map(mapped, truth, match_radius(mission.field.plant_spacing_m))
    return out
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
    p = summary.get("perception") or {}
    truth = p.get("truth")
    if p.get("detector") == "model":
        lost = f", camera lost: {p['camera_lost']}" if p.get("camera_lost") else ""
        bad = f", {p['undecodable']} undecodable" if p.get("undecodable") else ""
        table.add_row(
            "scout camera",
            f"{p.get('frames', 0)} frames{bad}, {p['mapped_positives']} positives mapped{lost}",
        )
        fixes = ", ".join(f"fix type {k} x {v}" for k, v in sorted(
            (p.get("fix_types") or {}).items()))
        table.add_row("map anchored to", f"{p.get('anchored_to', '-')}"
                      + (f"; frames under {fixes}" if fixes else ""))
    if truth and truth.get("true_positives"):
        table.add_row(
            f"recall / precision (vs truth, 1:1 within {truth['match_m']:.2f} m)",
            f"{_fmt(truth['recall'], pct=True)} / {_fmt(truth['precision'], pct=True)}"
            f" (median position error {_fmt(truth['error_median_m'])} m,"
            f" {truth['duplicates']} duplicates)",
        )
        shape = truth.get("shape") or {}
        table.add_row(
            "map offset; shape recall / precision",
            f"{_fmt(truth.get('offset_m'))} m; {_fmt(shape.get('recall'), pct=True)} / "
            f"{_fmt(shape.get('precision'), pct=True)}"
            f" (median {_fmt(shape.get('error_median_m'))} m)",
        )
    by = ", ".join(f"{k} {v}" for k, v in sorted(summary["frames_by_source"].items()))
    table.add_row("frames", f"{summary['frames']} ({by})" if by else "0")
    if summary.get("frames_dropped"):
        table.add_row("frames dropped (disk full)", f"[red]{summary['frames_dropped']}[/]")
    if summary.get("disk_full"):
        lost = ", ".join(summary["files_not_written"]) or "none"
        table.add_row("[red]disk full[/]", f"[red]{summary['telemetry_rows_lost']} telemetry rows "
                      f"lost, not written: {lost}; the journal holds the run[/]")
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
        fs += f", landed in place ({v['escalation']})" if v.get("escalation") else ""
        table.add_row(
            f"{name} ({v['role']})",
            f"{state}, {fence}{fs}; {v['distance_m']:.0f} m flown, battery used "
            f"{_fmt(v['battery_used_frac'], pct=True)}, left "
            f"{_fmt(v['battery_left_frac'], pct=True)}",
        )
    for error in summary.get("errors") or []:
        table.add_row("[red]error[/]", f"[red]{escape(error)}[/]")
    faults = ", ".join(f"{k} x{n}" for k, n in sorted(summary["faults"].items())) or "none"
    table.add_row("faults met", faults)
    ratio = summary["sim_wall_ratio"]
    segments = summary.get("segments", 1)
    table.add_row(
        "simulated / wall time",
        f"{summary['sim_time_s']:.0f} s / {summary['wall_time_s']:.1f} s"
        + (f" = {ratio:.0f}x" if ratio and segments == 1 else "")
        + (f" ({segments} segments; wall time of the last)" if segments > 1 else ""),
    )
    return table
