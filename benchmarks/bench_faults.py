"""The fault matrix: every way out of a flight ends with the drones on the ground.

One row per scenario, each a whole mission in the in-process sim (simulated clock, no
pixels): winds of 0-25 m/s, GPS noise of 1-20 m, each README fault and all of them
together, a full disk (a ``DatasetWriter`` whose disk fills after 5 frames: a real
full disk cannot be had cheaply), an unexpected error in the scout's flight (raised
at its tenth step: a +-1e308 Q-table once overflowed there, and is now refused at load),
and a run killed (in process, at a journal write: nothing after
it is recorded) at scout steps 8-22, at the scout's landing, and in the capture planner's tour
(after its third visit, its second orbit, at its 20th frame), then resumed. Per row:
how each drone ended (landed inside the fence, landed in place after an escalation,
or NOT LANDED), the failsafes, frames (dropped), whether ``run_end`` was written, and
for the kills whether the resumed run's frames and orbits equal the uninterrupted run's
(if not: how many frames were taken before the kill, how many of those were taken
again after the resume, and how many frames of the visits flown after it were not taken
because the killed run had used their ids), and its map (``detections.geojson``) against
the uninterrupted one's: entries, and those with one of the same class within 0.5 m.
A resumed run's simulated drones keep the
charge they had at the kill.
Winds of 20 and 25 m/s are refused by ``check`` / ``rehearse``; here they are flown
anyway, to show the in-flight escalation.

    python benchmarks/bench_faults.py            # the demo mission, shortened (--steps)
    python benchmarks/bench_faults.py --full     # the demo mission as it is
    python benchmarks/bench_faults.py --policy dqn   # the paper's capture DQN
    python benchmarks/bench_faults.py --detector model   # the scout's camera and detector

With ``--detector model`` the scout maps with the package's detector on rendered frames
(the demo's own setting) instead of the simulator's oracle sensor; each such flight
renders and detects its scout frames, so only the baseline and the kills are flown.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

import yaml
from rich.console import Console
from rich.table import Table

from aqr_field.cli.fly import apply_faults, parse_faults
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.flight import executor as executor_mod
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import TELEMETRY, Journal, last_battery, read_journal
from aqr_field.mission import load_mission
from aqr_field.perception.frames import scout_frame_source
from aqr_field.perception.map_files import DETECTIONS_FILE
from aqr_field.policy.package import load_package
from aqr_field.vehicles.factory import build_fleet

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
README_FAULTS = [
    "gps-jump@120",
    "link-loss@200+20:capture",
    "gust@300",
    "low-battery@350:scout",
    "reject:gimbal",
    "timeout:takeoffx1",
]


class Killed(SystemExit):
    """Stands in for SIGKILL: no handler catches it, nothing after it is journalled."""


class FullDiskWriter(DatasetWriter):
    room = 5

    def write_frame(self, *args, **kwargs):
        if self.room <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= 1
        return super().write_frame(*args, **kwargs)


def raising_journal(ev_name: str, count: int, error: BaseException, once: bool = False):
    """A journal that raises ``error`` at its ``count``-th ``ev_name`` (and every one after,
    unless ``once``): ``Killed`` stands in for SIGKILL, any other error for a defect."""

    class RaisingJournal(Journal):
        seen = 0

        def write(self, ev, **data):
            record = super().write(ev, **data)
            if ev == ev_name:
                type(self).seen += 1
                if type(self).seen == count or (type(self).seen > count and not once):
                    raise error
            return record

    return RaisingJournal


def fly(mission_path: Path, run_dir: Path, *, faults=(), resume=False, wind=None) -> dict:
    mission = load_mission(mission_path)
    if wind is not None:
        sim = mission.sim.model_copy(
            update={"wind": mission.sim.wind.model_copy(update={"mean_m_s": wind})}
        )
        mission = mission.model_copy(update={"sim": sim})
    package = load_package(mission.policy_path)
    # resumed, the simulated drones keep the charge they had at the kill
    charge = last_battery(run_dir / TELEMETRY) if resume else None
    fleet = build_fleet(mission, "sim", images=False, battery_frac=charge)
    apply_faults(fleet, parse_faults(list(faults), mission), mission)
    run_dir.mkdir(parents=True, exist_ok=True)
    frames = None
    if mission.scout.detector == "model":  # the scout camera's frames, rendered
        frames = scout_frame_source(mission, world=fleet.world,
                                    drone_name=mission.vehicle_for("scout").name)
    ex = MissionExecutor(
        mission, package, fleet.vehicles, run_dir, plants=fleet.plants, camera=fleet.camera,
        resume=resume, scout_frames=frames,
    )

    async def main():
        try:
            return await ex.run()
        finally:
            await fleet.close()

    summary = asyncio.run(main())
    fence = mission.geofence_area()
    ends = {}
    for name, drone in fleet.world.vehicles.items():
        e, n, _ = drone.true_enu()
        landed = drone.on_ground and not drone.armed
        escalated = summary["vehicles"][name].get("escalation")
        ends[name] = (
            "NOT LANDED" if not landed
            else f"landed in place ({escalated})" if escalated
            else "landed, inside" if fence.contains_enu(e, n) else "landed, OUTSIDE"
        )
    summary["ends"] = ends
    return summary


def _map_entries(run_dir: Path) -> list[tuple[str, float, float]]:
    """``detections.geojson``'s entries: class, lon, lat."""
    doc = json.loads((run_dir / DETECTIONS_FILE).read_text())
    return [(f["properties"]["class"], *f["geometry"]["coordinates"]) for f in doc["features"]]


def _map_match(entries: list, baseline: list, within_m: float = 0.5) -> str:
    """The resumed map against the uninterrupted one: entries, and how many of them have an
    entry of the same class within ``within_m`` (less than half the plant spacing) there."""
    m_per_deg = 111_320.0
    def near(a) -> bool:
        return any(b[0] == a[0] and math.hypot((a[1] - b[1]) * m_per_deg * math.cos(
            math.radians(a[2])), (a[2] - b[2]) * m_per_deg) < within_m for b in baseline)
    matched = sum(near(a) for a in entries)
    return f"{len(entries)} vs {len(baseline)} entries, {matched} within {within_m:g} m"


def _row(table: Table, name: str, summary: dict | None, events: list[dict], wall: float,
         same: str = "") -> None:
    if summary is None:
        table.add_row(name, "-", "-", "-", "-", same, f"{wall:.1f}")
        return
    fs = sorted({f"{e['vehicle']}:{e['failsafe']}" for e in events if e["ev"] == "failsafe"})
    dropped = summary.get("frames_dropped", 0)
    table.add_row(
        name,
        "; ".join(f"{k} {v}" for k, v in summary["ends"].items()),
        ", ".join(fs) or "none",
        f"{summary['frames']}" + (f" ({dropped} dropped)" if dropped else ""),
        "yes" if any(e["ev"] == "run_end" for e in events) else "NO",
        same,
        f"{wall:.1f}",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", action="store_true", help="the demo mission's own step counts")
    ap.add_argument("--steps", default="60,20", help="scout,capture steps when not --full")
    ap.add_argument("--policy", default=None, choices=("planner", "dqn"),
                    help="capture.policy (default: the demo mission's)")
    ap.add_argument("--detector", default="oracle", choices=("oracle", "model"),
                    help="scout.detector: the sim's oracle sensor (default), or the package's "
                         "detector on rendered frames (baseline and kills only)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-faults-"))
    doc = yaml.safe_load((MISSIONS / "demo.yaml").read_text())
    if not args.full:
        doc["scout"]["steps"], doc["capture"]["steps"] = (int(v) for v in args.steps.split(","))
    # no capture pixels here; the scout maps with the simulator's oracle sensor unless
    # --detector model (its camera frames are rendered whatever the capture images)
    doc["scout"]["detector"] = args.detector
    camera = args.detector == "model"
    if args.policy:
        doc["capture"]["policy"] = args.policy
    doc["policy"], doc["output"] = str(MISSIONS / doc["policy"]), str(work / "runs")
    mission_path = work / "demo.yaml"
    mission_path.write_text(yaml.safe_dump(doc))
    table = Table(title="fault matrix (in-process sim, " + ("demo" if args.full else
                  f"demo with {args.steps} scout,capture steps") +
                  f", scout.detector {args.detector})")
    for col in ("scenario", "end of each drone", "failsafes", "frames", "run_end",
                "resumed = uninterrupted", "wall s"):
        table.add_column(col)

    def run(name: str, path=mission_path, **kw) -> dict:
        run_dir = work / name.replace(" ", "_").replace("/", "_")
        t = time.monotonic()
        summary = fly(path, run_dir, **kw)
        _row(table, name, summary, read_journal(run_dir / "journal.jsonl"),
             time.monotonic() - t)
        return summary

    baseline = run("baseline (wind 3)")
    for w in () if camera else (0, 10, 15, 20, 25):
        run(f"wind {w} m/s", wind=float(w))
    for sigma in () if camera else (1, 5, 20):
        doc_g = {**doc, "sim": {**doc["sim"], "gps": {**doc["sim"]["gps"], "sigma_m": sigma}}}
        p = work / f"gps{sigma}.yaml"
        p.write_text(yaml.safe_dump(doc_g))
        run(f"GPS sigma {sigma} m", path=p)
    for f in () if camera else README_FAULTS:
        run(f"fault {f}", faults=[f])
    if not camera:
        run("all README faults", faults=README_FAULTS)
        real_writer = executor_mod.DatasetWriter
        executor_mod.DatasetWriter = FullDiskWriter
        try:
            run("disk full after 5 frames")
        finally:
            executor_mod.DatasetWriter = real_writer
        executor_mod.Journal = raising_journal(
            "scout_step", 10, RuntimeError("stand-in defect at scout step 10"), once=True
        )
        try:
            run("error in flight at scout step 10")
        finally:
            executor_mod.Journal = Journal

    base_dir = work / "baseline_(wind_3)"
    base_events = read_journal(base_dir / "journal.jsonl")
    frames0 = sorted(e["frame_id"] for e in base_events if e["ev"] == "frame")
    map0 = _map_entries(base_dir)
    kills = [("scout_step", k) for k in (8, 10, 12, 14, 16, 18, 20, 22)]
    # the scout's landing (the map final), the capture phase, an orbit done, a mid-orbit frame
    kills += [("landed", 1),
              ("capture_step" if doc["capture"].get("policy") == "dqn" else "visit_done", 3),
              ("orbit_done", 2), ("frame", 20)]
    for ev, count in kills:
        name = f"SIGKILL at {ev} {count} + resume"
        run_dir = work / f"kill_{ev}_{count}"
        t = time.monotonic()
        executor_mod.Journal = raising_journal(ev, count, Killed())
        try:
            fly(mission_path, run_dir)
            killed = False
        except Killed:
            killed = True
        finally:
            executor_mod.Journal = Journal
        summary = fly(mission_path, run_dir, resume=True) if killed else None
        events = read_journal(run_dir / "journal.jsonl")
        frames = sorted(e["frame_id"] for e in events if e["ev"] == "frame")
        cut = next((i for i, e in enumerate(events) if e["ev"] == "resume"), len(events))
        before = [e for e in events[:cut] if e["ev"] == "frame"]
        after = [e for e in events[cut:] if e["ev"] == "frame"]
        # flown again: a frame taken before the kill taken again after it, under its id or
        # another (the same planned pose: a plant's visit is planned the same every time)
        def pose(e):  # recovered frames (on disk, not yet journalled at the kill) have none
            return tuple(e.get("planned") or ())

        ids, poses = {e["frame_id"] for e in before}, {pose(e) for e in before} - {()}
        again = sum(e["frame_id"] in ids or pose(e) in poses for e in after)
        # not taken: a planner visit flown after the resume (not the one it finished) short
        # of its frames, their ids counted as taken (the killed run had used them)
        resumed = {e["plant"] for e in events[cut:] if e["ev"] == "visit_resumed"}
        missing = sum(
            e["orbit_waypoints"] + 1 - sum(f.get("plant") == e["plant"] for f in after)
            for e in events[cut:] if e["ev"] == "visit_start" and e["plant"] not in resumed
        )
        same = (
            "not killed" if not killed
            else "yes" if frames == frames0 and summary["orbits"] == baseline["orbits"]
            else f"NO ({len(frames)} vs {len(frames0)} frames, {summary['orbits']} vs "
            f"{baseline['orbits']} orbits; {len(before)} before the kill, "
            f"{again} of them flown again; {missing} not taken under a used id)"
        )
        if killed:
            same += "; map " + _map_match(_map_entries(run_dir), map0)
        _row(table, name, summary, events, time.monotonic() - t, same)
    Console(width=200).print(table)
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
