"""The mission executor: preflight, both drones' flights, failsafes, journal and resume.

One asyncio task per vehicle flies its phases in turn (scout, capture, or both for a
single ``both`` vehicle): take-off, the phase(s), return and land. The coordinator
hands the capture drone its region through a queue, so neither drone waits on the
other for longer than the coordinator's bound. A failsafe (``flight_agent``) cancels
the vehicle's phase task and takes over; Ctrl-C (SIGINT) triggers the return of every
airborne vehicle. Every wait is bounded: a wait past its bound is journalled
(``wait_stuck``) and the vehicle returns and lands, and no flight outlasts its battery
(``_flight_time_guard``). Every event goes to the journal first; frames go through the
``DatasetWriter`` (atomic) and are journalled after they are committed, so a resumed
run (``resume=True``) reconciles the two and skips what is done.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aqr_field.dataset.layout import read_index
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.errors import AqrError, ConfigError, MissionError, VehicleError
from aqr_field.field.camera import CLASS_NAMES, Camera, class_of_stage
from aqr_field.field.geo import GridMap
from aqr_field.flight.autopilot_params import (
    AutopilotParam,
    apply_params,
    describe_params,
    failsafe_params,
    fence_cylinder_params,
)
from aqr_field.flight.capture_phase import run_capture
from aqr_field.flight.capture_tour import run_tour_capture
from aqr_field.flight.context import RunContext
from aqr_field.flight.coordinator import HANDOVER_WAIT_S, Coordinator
from aqr_field.flight.flight_agent import CommandFailed, FlightAgent, FlightStuck
from aqr_field.flight.journal import (
    JOURNAL,
    TELEMETRY,
    Journal,
    ResumeState,
    TelemetryCsv,
    read_journal,
    segment_totals,
)
from aqr_field.flight.plant_ids import PlantIds
from aqr_field.flight.run_summary import summarise
from aqr_field.flight.scout_phase import ORACLE_SIGMA_M, run_scout, set_camera_map_model
from aqr_field.mission import FIX_TYPES, Mission
from aqr_field.perception.detection_map import DetectionMap
from aqr_field.perception.frames import FrameSource
from aqr_field.perception.gcp import ground_control_points
from aqr_field.perception.map_files import (
    DETECTIONS_FILE,
    TRUTH_FILE,
    detections_geojson,
    truth_geojson,
    write_geojson,
)
from aqr_field.perception.scout_perception import load_scout_detector, replay_frame
from aqr_field.planning.orbit import PlantMap
from aqr_field.policy.package import PolicyPackage
from aqr_field.vehicles.base import Vehicle

__all__ = ["MissionExecutor", "preflight_plan"]

MIN_ARM_BATTERY_MARGIN = 0.10  # above the reserve, or the vehicle does not take off
CONNECT_TIMEOUT_S = 30.0
# a resumed camera run's map takes the GPS bias of the frames after the restart as
# unrelated to the frames before (the receiver restarted, or minutes passed): this many
# bias correlation times between them in the map's frame times
RESUME_DECORRELATED_TAUS = 10.0


def _pose_list(pose) -> list[float] | None:
    """A dataset index's camera pose as the journal's ``frame`` events hold it."""
    keys = ("east_m", "north_m", "up_m", "yaw_deg", "pitch_deg")
    if not isinstance(pose, dict) or not all(isinstance(pose.get(k), (int, float)) for k in keys):
        return None
    return [float(pose[k]) for k in keys]


def _to_stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def preflight_plan(mission: Mission, package: PolicyPackage) -> list[str]:
    """Problems with flying ``mission`` with ``package``, before anything connects or arms."""
    problems = []
    grid, fence = mission.grid_map(), mission.geofence_area()
    if mismatch := package.grid_problem(mission):
        return [mismatch]
    alt = mission.altitudes.scout_m
    for col in range(grid.cols):
        for row in range(grid.rows):
            e, n = grid.cell_center_enu(col, row)
            if not fence.contains_enu(float(e), float(n), alt):
                problems.append(f"geofence: cell ({col}, {row}) at {alt:g} m is outside the fence")
                return problems
    top = max(mission.altitudes.orbit_passes_m + [alt, mission.altitudes.capture_m])
    if top > fence.max_alt_m:
        problems.append(
            f"geofence: flight altitude {top:g} m is above the ceiling {fence.max_alt_m:g} m"
        )
    return problems


# a loop being shut down (the run's task cancelled) may no longer advance a simulated
# clock: the last landing then gets this many wall seconds to be commanded and seen
LAST_LANDING_ON_SHUTDOWN_S = 10.0


async def _last_landing(agent: FlightAgent) -> None:
    """``agent.last_landing_attempt()``, bounded in wall time while the loop shuts down."""
    task = asyncio.current_task()
    cancelling = getattr(task, "cancelling", lambda: 0)()  # Python 3.11+
    if not cancelling:
        await agent.last_landing_attempt()
        return
    with contextlib.suppress(TimeoutError, asyncio.TimeoutError):
        await asyncio.wait_for(agent.last_landing_attempt(), LAST_LANDING_ON_SHUTDOWN_S)


class MissionExecutor:
    """Fly ``mission`` with ``package`` on ``vehicles`` and keep the run's records in ``run_dir``.

    Parameters
    ----------
    mission : Mission
    package : PolicyPackage
    vehicles : dict of name -> Vehicle
        One per ``mission.vehicles`` entry.
    run_dir : Path
        Created by the caller; journal, telemetry and dataset go there.
    plants : plant map, optional
        ENU plant map (the simulator's truth, or a surveyed map): orbit centres and
        projected labels.
    route : str, optional
        Overrides ``mission.scout.route``.
    resume : bool
        Continue the run recorded in ``run_dir``.
    confirm : callable, optional
        Shown one row per vehicle (system id, autopilot, vehicle type, distance from
        the field, battery) once connected and before arming; False arms nothing.
    scout_frames : FrameSource, optional
        The scout camera of a ``scout.detector: model`` mission
        (``perception.frames.scout_frame_source``); without one the scout maps nothing.
    """

    def __init__(
        self,
        mission: Mission,
        package: PolicyPackage,
        vehicles: dict[str, Vehicle],
        run_dir: str | Path,
        *,
        plants: PlantMap | None = None,
        route: str | None = None,
        resume: bool = False,
        camera: Camera | None = None,
        handover_wait_s: float = HANDOVER_WAIT_S,
        max_flight_s: float | None = None,
        extra_params: list[AutopilotParam] | None = None,
        notify: Callable[[str], None] | None = None,
        confirm: Callable[[list[dict]], bool] | None = None,
        scout_frames: FrameSource | None = None,
    ):
        self.mission = mission
        self.package = package
        self.vehicles = vehicles
        self.run_dir = Path(run_dir)
        self.plants = plants
        self.route = route
        self.resume = resume
        self.camera = camera
        self.handover_wait_s = handover_wait_s
        self.max_flight_s = max_flight_s  # None: the battery's capacity (flight-time guard)
        self.extra_params = list(extra_params or [])  # e.g. PX4 SITL's battery simulation
        self.notify = notify or _to_stderr  # what the operator must see, one line each
        self.confirm = confirm  # shown what will fly before arming; False: nothing arms
        self.scout_frames = scout_frames
        self.agents: dict[str, FlightAgent] = {}
        self.ctx: RunContext | None = None
        self.interrupted = False
        self.wall_start = time.monotonic()
        self.sim_start = 0.0
        self.recovered_frames = 0
        self.earlier_segments: list[dict] = []  # a resumed run's killed flights (telemetry)
        self.files_not_written: list[str] = []  # the end's maps a full disk refused
        self._library_logged = False

    # ------------------------------------------------------------- set-up
    def _open_records(self) -> tuple[Journal, DatasetWriter, ResumeState]:

        path = self.run_dir / JOURNAL
        state = ResumeState()
        if self.resume:
            if not path.exists():
                raise ConfigError(f"--resume: {self.run_dir} has no {JOURNAL} to resume from")
            events = read_journal(path)
            state = ResumeState.from_events(events)
            first = next((e for e in events if e["ev"] == "run_start"), {})
            if first.get("mission") not in (None, self.mission.name):
                raise ConfigError(
                    f"--resume: {self.run_dir} is a run of mission "
                    f"{first.get('mission')!r}, not {self.mission.name!r}"
                )
            recorded = first.get("sim")
            if recorded is not None and recorded != self._sim_settings():
                raise ConfigError(
                    f"--resume: {self.run_dir} was flown with sim settings {recorded}, not "
                    f"{self._sim_settings()}; resume with the same --seed/--wind/--gps-sigma"
                )
            recorded_route = first.get("route")
            if self.route is not None and recorded_route not in (None, self.route):
                raise ConfigError(
                    f"--resume: the run flew the {recorded_route} route, not --route {self.route}"
                )
            self.route = self.route or recorded_route
            if state.finished:
                raise ConfigError(f"--resume: the run in {self.run_dir} already finished")
        journal = Journal(path)
        writer = DatasetWriter(self.run_dir / "dataset", seed=self.mission.sim.seed)
        # frames committed to the dataset but not yet journalled (killed in between)
        for record in read_index(self.run_dir / "dataset"):
            fid = record["frame_id"]
            if fid not in state.frames:
                positives = [
                    int(b[5])
                    for b in record.get("boxes", [])
                    if int(b[0]) in (1, 2) and b[5] is not None
                ]
                state.frames[fid] = journal.write(
                    "frame",
                    vehicle=None,
                    frame_id=fid,
                    source=record.get("source"),
                    aqr=record.get("aqr"),
                    positives=positives,
                    recovered=True,
                    time_s=record.get("time_s"),
                    # where it was taken: the capture planner's record of what is framed
                    pose=_pose_list(record.get("pose")),
                )
                self.recovered_frames += 1
        return journal, writer, state

    async def _preflight(self, journal: Journal) -> None:
        problems = preflight_plan(self.mission, self.package)
        if problems:
            raise MissionError(problems)
        # a model mission without a loadable detector stops here, before anything connects
        self.ctx.detector = load_scout_detector(self.mission, self.package)
        grid, fence = self.mission.grid_map(), self.mission.geofence_area()
        telemetry = TelemetryCsv(
            self.run_dir / TELEMETRY, segment=self.ctx.resume.resumes + int(self.resume)
        )
        self.earlier_segments = segment_totals(telemetry.path, before=telemetry.segment)
        telemetry.paused = lambda: journal.disk_full  # a full disk's space is the journal's
        self._telemetry = telemetry
        for spec in self.mission.vehicles:
            vehicle = self.vehicles[spec.name]
            agent = FlightAgent(vehicle, spec.role, self.mission, grid, fence, journal, telemetry)
            agent.notify = self.notify
            if spec.fixed_pitch_deg is not None:
                agent.fixed_pitch_deg = spec.fixed_pitch_deg
                vehicle.fix_camera(spec.fixed_pitch_deg)
            self.agents[spec.name] = agent
        await asyncio.gather(*(a.start(CONNECT_TIMEOUT_S) for a in self.agents.values()))
        for agent in self.agents.values():  # before a single command or write reaches it
            s = agent.state
            if not self.resume and (s.armed or s.in_air):
                raise VehicleError(
                    f"{agent.name}: the vehicle is already {'flying' if s.in_air else 'armed'} "
                    f"(mode {s.flight_mode}); another program may be flying it. Not taking "
                    "it over (land and disarm it first, or --resume the run that flew it)"
                )
        for agent in self.agents.values():
            agent.owned = True
        await self._identify_and_confirm(grid)
        for agent in self.agents.values():
            await self._autopilot_params(agent)
            await self._autopilot_fence(agent, grid, fence)
        reserve = self.mission.battery.reserve_frac
        for agent in self.agents.values():
            e, n = agent.home_enu
            if not fence.contains_enu(e, n, 0.0):
                raise VehicleError(
                    f"{agent.name}: home ({e:.1f}, {n:.1f}) m is outside the "
                    "geofence; move the vehicle or the fence"
                )
            # a resumed run's vehicle with nothing left to fly does not arm: its charge is moot
            low = agent.battery.remaining_frac < reserve + MIN_ARM_BATTERY_MARGIN
            if low and self._work_left(agent):
                raise VehicleError(
                    f"{agent.name}: battery {agent.battery.remaining_frac:.0%} is "
                    f"below the reserve {reserve:.0%} + "
                    f"{MIN_ARM_BATTERY_MARGIN:.0%}; not arming"
                )
            if agent.gps_info is not None and agent.gps_info.fix_type < 3:
                raise VehicleError(f"{agent.name}: no 3-D GPS fix")
        self._warn_fix()
        journal.write(
            "preflight_ok",
            time_s=self._now(),
            package=self.package.manifest.get("name", self.package.source),
            signature=getattr(self.package, "signature", None),
            vehicles={
                a.name: {
                    "role": a.role,
                    "home_enu": a.home_enu,
                    "battery": a.battery.remaining_frac,
                }
                for a in self.agents.values()
            },
        )

    async def _autopilot_params(self, agent: FlightAgent) -> None:
        """Read (and with ``safety.autopilot_failsafes: set``, set) the autopilot's failsafe
        parameters, journal them and show them, before anything arms; or refuse."""
        vehicle = agent.vehicle
        if not vehicle.has_params:
            return  # the in-process sim: its failsafes are built from the mission itself
        mode = self.mission.safety.autopilot_failsafes
        wanted = failsafe_params(self.mission, getattr(vehicle.clock, "speed", 1.0))
        records = await apply_params(vehicle, wanted + self.extra_params, mode == "set")
        self.ctx.journal.write(
            "autopilot_params", vehicle=agent.name, mode=mode, params=records, time_s=self._now()
        )
        shown = describe_params(records)
        self.notify(f"{agent.name}: autopilot parameters ({mode}): {shown}")
    async def _autopilot_fence(self, agent: FlightAgent, grid: GridMap, fence) -> None:
        """Give the mission's fence to the autopilot (``safety.autopilot_fence``), which then
        returns on a breach (GF_ACTION) even with the link lost: PX4's cylinder around home
        just enclosing it (GF_MAX_HOR_DIST / GF_MAX_VER_DIST, set like the failsafe
        parameters), and the polygon itself uploaded. Journalled and shown; a refused
        polygon is said in one line and the flight goes on under the cylinder and
        aqr-fly's own fence."""
        vehicle = agent.vehicle
        if self.mission.safety.autopilot_fence == "off":
            return
        cylinder = []
        if vehicle.has_params:
            cylinder = await apply_params(
                vehicle, fence_cylinder_params(fence, agent.home_enu), set_them=True
            )
        if not vehicle.has_fence_upload:
            if cylinder:
                self.ctx.journal.write("autopilot_fence", vehicle=agent.name, uploaded=False,
                                       cylinder=cylinder, time_s=self._now())
            return
        backstop = f"; cylinder around home: {describe_params(cylinder)}" if cylinder else ""
        polygon = []
        for e, n in fence.polygon_enu:
            lat, lon, _ = grid.enu_to_geodetic(float(e), float(n), 0.0)
            polygon.append((float(lat), float(lon)))
        try:
            await vehicle.upload_fence(polygon)
        except AqrError as err:
            self.ctx.journal.write("autopilot_fence", vehicle=agent.name, uploaded=False,
                                   vertices=len(polygon), error=str(err), cylinder=cylinder,
                                   time_s=self._now())
            held = "the autopilot's cylinder and aqr-fly's own fence hold" if cylinder else (
                "aqr-fly's own fence holds, the autopilot's does not")
            self.notify(f"{agent.name}: the mission fence was not uploaded to the autopilot "
                        f"({err}); {held}{backstop}")
            return
        self.ctx.journal.write("autopilot_fence", vehicle=agent.name, uploaded=True,
                               vertices=len(polygon), cylinder=cylinder, time_s=self._now())
        self.notify(f"{agent.name}: mission fence uploaded to the autopilot "
                    f"({len(polygon)} vertices, breach: return){backstop}")

    async def _identify_and_confirm(self, grid: GridMap) -> None:
        """What answered each connection, checked, and (``confirm``) shown before arming.

        A vehicle farther from the field than ``safety.max_vehicle_distance_m``, that
        reports another vehicle type than a multicopter or another autopilot than PX4 (whose
        modes and failsafe parameters aqr-fly sets), or that answers with the system id of
        another of the mission's vehicles (one drone reached twice, or two drones with one
        MAV_SYS_ID), is not this mission's: refused.
        """
        limit = self.mission.safety.max_vehicle_distance_m
        rows = []
        by_sysid: dict[int, str] = {}
        for agent in self.agents.values():
            u, v = grid.enu_to_field(*agent.home_enu)
            off = math.hypot(
                max(0.0, -float(u), float(u) - grid.width_m),
                max(0.0, -float(v), float(v) - grid.length_m),
            )
            identity = getattr(agent.vehicle, "identity", None)
            row = {
                "vehicle": agent.name,
                "role": agent.role,
                "connection": getattr(agent.vehicle, "connection_url", "in-process sim"),
                **(await identity() if identity is not None else {}),
                "distance_from_field_m": round(off, 1),
                "battery": agent.battery.remaining_frac,
            }
            if off > limit:
                raise VehicleError(
                    f"{agent.name}: the vehicle on {row['connection']} is {off:.0f} m from the "
                    f"field (safety.max_vehicle_distance_m is {limit:g} m): not this "
                    "mission's vehicle; not arming"
                )
            kind = row.get("vehicle_type", "MULTICOPTER")
            if kind != "MULTICOPTER":
                raise VehicleError(
                    f"{agent.name}: the vehicle on {row['connection']} reports vehicle type "
                    f"{kind}, the mission flies multicopters; not arming"
                )
            autopilot = row.get("autopilot", "PX4")
            if autopilot != "PX4":
                raise VehicleError(
                    f"{agent.name}: the vehicle on {row['connection']} reports autopilot "
                    f"{autopilot}, aqr-fly flies PX4 (its flight modes and failsafe "
                    "parameters); not arming"
                )
            sysid = row.get("sysid")
            if sysid is not None and sysid in by_sysid:
                raise VehicleError(
                    f"{agent.name}: the vehicle on {row['connection']} answers as system "
                    f"{sysid}, as {by_sysid[sysid]} does: one drone reached twice, or two "
                    "drones with the same MAV_SYS_ID (give each its own); not arming"
                )
            if sysid is not None:
                by_sysid[sysid] = agent.name
            rows.append(row)
        self.ctx.journal.write("vehicles_identified", time_s=self._now(), vehicles=rows)
        if self.confirm is not None and not await asyncio.to_thread(self.confirm, rows):
            raise ConfigError("not confirmed: nothing was armed")

    def _journal_library_log(self, journal: Journal) -> None:
        """The flight library's own log lines (MAVSDK's), counted by kind, into the journal
        (the console showed the first line of each warning kind only)."""
        if self._library_logged:
            return
        self._library_logged = True
        kinds = {
            (e["level"], e["kind"]): e for v in self.vehicles.values() for e in v.library_log()
        }
        if kinds:
            journal.write("library_log", time_s=self._now(), kinds=list(kinds.values()))

    def _warn_fix(self) -> None:
        """One warning before arming when the mission models an RTK receiver and a
        vehicle reports less than an RTK fix: the map's sigmas and gates assume 2 cm."""
        if not self.mission.gps.expects_rtk:
            return
        fixes = {a.name: None if a.gps_info is None else int(a.gps_info.fix_type)
                 for a in self.agents.values()}
        short = {n: f for n, f in fixes.items() if f is None or f < FIX_TYPES["rtk_float"]}
        if not short:
            return
        which = ", ".join(f"{n} fix type {f}" for n, f in short.items())
        print(f"warning: gps: the mission expects RTK (kind rtk) but {which} (RTK float is "
              "5, fixed 6): the map will be only as good as that fix", file=sys.stderr)
        self.ctx.journal.write("gps_fix_warning", vehicles=short, expected="rtk",
                               time_s=self._now())

    def _sim_settings(self) -> dict | None:
        """The simulator settings a resumed run must share (the same field and noise);
        None for real vehicles (no simulated world: ``sim:`` is not theirs to read)."""
        if self.plants is None:
            return None
        sim = self.mission.sim
        return {"seed": sim.seed, "wind_m_s": sim.wind.mean_m_s,
                "gps_sigma_m": self.mission.simulated_gps().sigma_m}

    def _now(self) -> float:
        first = next(iter(self.vehicles.values()))
        return first.clock.now()

    # ------------------------------------------------------------- flight
    def _capture_left(self, agent: FlightAgent) -> bool:
        done = self.ctx.resume.phases_done
        return (
            agent.role in ("capture", "both")
            and "capture" not in done
            and f"capture:{agent.name}" not in done
        )

    def _work_left(self, agent: FlightAgent) -> bool:
        done = self.ctx.resume.phases_done
        scout = agent.role in ("scout", "both") and "scout" not in done
        return scout or self._capture_left(agent)

    async def _flow(self, agent: FlightAgent) -> None:

        m = self.mission
        done = self.ctx.resume.phases_done
        planner = m.capture.policy == "planner"
        if agent.role in ("scout", "both") or not planner:
            await agent.takeoff(m.altitudes.scout_m)
        if agent.role in ("scout", "both") and "scout" not in done:
            await run_scout(agent, self.ctx)
        if self._capture_left(agent):
            if planner:  # waits on the ground for the first cluster, takes off itself
                layer = [a.name for a in self.agents.values() if a.role != "scout"]
                await run_tour_capture(agent, self.ctx, layer=layer.index(agent.name))
            else:
                await run_capture(agent, self.ctx)
        if agent.in_air or (agent.state is not None and agent.state.armed):
            await agent.return_and_land()
        else:
            agent.phase = "landed"
            self.ctx.journal.write(
                "vehicle_done", vehicle=agent.name, time_s=self._now(),
                detail="nothing to fly: stayed on the ground",
            )

    async def _fly(self, agent: FlightAgent) -> None:
        if self.interrupted:  # Ctrl-C came during preflight: nothing takes off
            self.ctx.journal.write(
                "not_flown",
                vehicle=agent.name,
                time_s=self._now(),
                detail="interrupted before take-off",
            )
            agent.phase = "not flown"
            return
        if not self._work_left(agent):
            self.ctx.journal.write(
                "vehicle_done",
                vehicle=agent.name,
                time_s=self._now(),
                detail="nothing left for this vehicle in the journal",
            )
            if agent.role in ("scout", "both"):
                self.ctx.coordinator.scout_done()
            agent.phase = "done"
            return
        agent.mission_task = asyncio.create_task(self._flow(agent), name=f"{agent.name}-flow")
        guard = asyncio.create_task(self._flight_time_guard(agent), name=f"{agent.name}-guard")
        try:
            await agent.mission_task
        except asyncio.CancelledError:
            if agent.failsafe is None:
                raise
        except Exception as err:  # noqa: BLE001 - every way out ends in return and land
            self._abort(agent, err)
        finally:
            guard.cancel()
            if agent.role in ("scout", "both"):
                with contextlib.suppress(Exception):  # the abort above already covers it
                    self.ctx.coordinator.scout_done()
        if agent.failsafe is not None:
            await agent.finish_failsafe()
        if agent.airborne:
            await _last_landing(agent)

    def _abort(self, agent: FlightAgent, err: Exception) -> None:
        """A vehicle's mission task ended with ``err``: journal it, return and land it.

        A command that failed every retry, or a stuck wait, ends this vehicle's flight
        only; anything else (a defect, a full disk outside the frame writer, a policy
        producing non-finite values) is unexpected, and every other drone returns too.
        """
        expected = isinstance(err, (CommandFailed, VehicleError))
        detail = str(err) if expected else f"{type(err).__name__}: {err}"
        self.ctx.journal.write(
            "abort",
            vehicle=agent.name,
            error=detail,
            unexpected=not expected,
            time_s=self._now(),
            phase=agent.phase,
        )
        name = "stuck" if isinstance(err, FlightStuck) else "command" if expected else "error"
        if agent.in_air:
            agent.trigger(name, "rtl", detail)
        elif agent.state is not None and agent.state.armed:
            agent.trigger(name, "disarm", detail)
        else:
            agent.phase = "aborted on the ground"
        if not expected:
            self._return_all("peer_error", f"{agent.name} aborted ({detail}): return and land")

    async def _flight_time_guard(self, agent: FlightAgent) -> None:
        """The last bound on every wait of a flight: no flight outlasts its battery.

        The low-battery failsafe normally ends a long flight first; this fires only if
        something kept the mission waiting past the battery's whole capacity (in the
        vehicle's clock) with the battery failsafe silent, and returns and lands it.
        """
        limit_s = self.max_flight_s or self.mission.battery.capacity_min * 60.0
        while not (agent.in_air or (agent.state is not None and agent.state.armed)):
            await agent.clock.sleep(1.0)  # a capture drone waiting on the ground for work
        await agent.clock.sleep(limit_s)
        self.ctx.journal.write(
            "wait_stuck",
            vehicle=agent.name,
            wait="mission",
            phase=agent.phase,
            held_s=limit_s,
            time_s=self._now(),
        )
        flown = agent.distance_m
        agent.trigger(
            "flight_time",
            "rtl" if agent.in_air else "disarm",
            f"the mission outlasted the battery's {limit_s / 60:g} min in the {agent.phase} "
            f"phase: {flown:.0f} m flown, {flown / limit_s:.1f} m/s on average against a "
            f"{self.mission.speeds.cruise_m_s:g} m/s cruise (slower than `check` planned, "
            "or a wait that never ended); return and land",
        )

    def interrupt(self) -> None:
        """Ctrl-C: every airborne vehicle returns and lands; the run then ends normally."""
        if self.interrupted:
            return
        self.interrupted = True
        self._return_all("interrupt", "Ctrl-C: return and land")

    def _return_all(self, name: str, detail: str) -> None:
        """Failsafe ``name`` on every vehicle still flying its mission: return and land
        the airborne, disarm the armed, stop the rest before they take off."""
        for agent in self.agents.values():
            if agent.failsafe is not None or not agent.owned:
                continue  # (a vehicle not yet found free at preflight is never commanded)
            if agent.in_air:
                agent.trigger(name, "rtl", detail)
            elif agent.state is not None and agent.state.armed:
                agent.trigger(name, "disarm", f"{detail} (before the climb: disarm)")
            elif agent.mission_task is not None and not agent.mission_task.done():
                agent.failsafe = name
                agent.mission_task.cancel()

    async def run(self) -> dict:
        """Fly the mission; returns the run summary (also written to ``summary.json``)."""

        journal, writer, state = self._open_records()
        self.sim_start = self._now()
        journal.write(
            "resume" if self.resume else "run_start",
            mission=self.mission.name,
            time_s=self.sim_start,
            wall=time.time(),
            recovered_frames=self.recovered_frames,
            route=self.route or self.mission.scout.route,
            sim=self._sim_settings(),
        )
        coordinator = Coordinator(
            self.package.qtable,
            self.mission.capture.top_k,
            journal,
            next(iter(self.vehicles.values())).clock,
            wait_s=self.handover_wait_s,
            detections=DetectionMap(plant_spacing_m=self.mission.field.plant_spacing_m,
                                    bias_sigma_m=self.mission.gps.bias_sigma_m,
                                    bias_tau_s=self.mission.gps.bias_tau_s),
        )
        coordinator.detections.set_gcps(ground_control_points(self.mission))
        for kind, cell, plants in state.scout_log:  # the coordinator as it was, in order
            where = None if cell is None else (int(cell[0]), int(cell[1]))
            if kind == "detection":
                coordinator.add_detections(plants, where)
            elif kind == "mapped":
                coordinator.add_positions([tuple(p) for p in plants], self.mission.grid_map())
            elif where is not None:
                coordinator.scout_visited(where)
        self.ctx = RunContext(
            self.mission,
            self.package,
            journal,
            writer,
            coordinator,
            state,
            route=self.route,
            plants=self.plants,
            camera=self.camera,
            frames=dict(state.frames),
            orbited=set(state.orbited),
            scout_frames=self.scout_frames,
            detections=coordinator.detections,
        )
        self._restore_map(state)
        if self.mission.capture.policy == "planner":  # visits are journalled by run plant id
            done = {self.ctx.plant_ids.map_id(p) for p in state.orbited | state.visited}
            coordinator.visited.update({p: "resumed" for p in done - {None}})
        loop = asyncio.get_running_loop()
        installed = False
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(signal.SIGINT, self.interrupt)
            installed = True
        try:
            await self._preflight(journal)
            outcomes = await asyncio.gather(
                *(self._fly(a) for a in self.agents.values()), return_exceptions=True
            )
            errors = [
                f"{name}: {type(o).__name__}: {o}"
                for name, o in zip(self.agents, outcomes, strict=True)
                if isinstance(o, BaseException)
            ]
            for error in errors:  # past every failsafe: recorded, the run still ends
                journal.write("flight_error", error=error, time_s=self._now())
            self._write_maps()
            summary = summarise(self)
            self._journal_library_log(journal)
            journal.write("run_end", time_s=self._now(), summary=summary, errors=errors)
            return summary
        finally:
            if installed:
                loop.remove_signal_handler(signal.SIGINT)
            for agent in self.agents.values():
                # the run is ending on an error: nothing is left in the air without a try
                # (a vehicle refused at preflight is another program's: never commanded)
                if agent.owned and agent.airborne and not agent.landing_attempted:
                    with contextlib.suppress(Exception):
                        await _last_landing(agent)
                await agent.stop()
            self._journal_library_log(journal)
            if getattr(self, "_telemetry", None) is not None:
                self._telemetry.close()
            with contextlib.suppress(OSError):  # a full disk: the frames' index is journalled
                writer.close()
            journal.close()

    def _restore_map(self, state: ResumeState) -> None:
        """A resumed run's detection map and ``ctx.plant_ids``, the run's id of each
        rebuilt plant.

        A camera's: every journalled frame's ground points (``map_frame``) replayed in
        order, refined where the run refined it (``map_refined``): the same map, healthy
        plants and ids included. (A journal without frames, from before they were
        journalled: its positives as last journalled, under other map ids.) The oracle's,
        only positives, keeps its ids.
        """
        ctx = self.ctx
        restored: dict[int, int] = {}  # rebuilt map id -> run id
        if state.map_log:
            set_camera_map_model(ctx)
            for kind, frame in state.map_log:
                if frame is not None:
                    replay_frame(ctx.detections, frame)
                elif kind == "refine":
                    ctx.detections.refine()
            restored = {k: k for k in range(len(ctx.detections.plants))}
            # this segment's clock starts again: its frames come after the replayed ones,
            # the GPS bias (the frames' offsets) decorrelated over the restart
            last = max((f["time_s"] for _, f in state.map_log if f is not None), default=0.0)
            ctx.map_time_offset = last + RESUME_DECORRELATED_TAUS * self.mission.sim.gps.bias_tau_s
        for run_id, plant in ({} if state.map_log else state.mapped).items():
            e, n = plant["enu"]
            cls = CLASS_NAMES.index(plant["class"])
            sigma = float(plant.get("sigma_m", 1.0))
            rebuilt = ctx.detections.add(
                float(e), float(n), cls, float(plant["confidence"]), sigma, 0.0
            )
            restored.setdefault(rebuilt.id, run_id)
        plants = self.plants
        if plants is not None and state.detected:  # the oracle's, at their true positions
            # in the order the scout found them, as the killed run added them: a plant's
            # map id (which visits, orbits and frame ids name) is its place in that order
            found = [p for kind, _, new in state.scout_log if kind == "detection" for p in new]
            classes = class_of_stage(np.asarray(plants.stage)[found])
            for p, c in zip(found, classes, strict=True):
                rebuilt = ctx.detections.add(float(plants.x_m[p]), float(plants.y_m[p]), int(c),
                                             1.0, ORACLE_SIGMA_M, 0.0)
                restored[rebuilt.id] = rebuilt.id
        ctx.plant_ids = PlantIds.rebuilt(restored, len(ctx.detections.plants), state.max_plant_id)

    def _write_maps(self) -> None:
        """``detections.geojson`` (what the scout mapped) and, with a plant map, the truth.

        Not on a full disk: the space left is the journal's and the summary's (the map is
        in the journal: ``mapped``, ``map_refined``); a map the disk refuses is journalled.
        """
        grid = self.mission.grid_map()
        journal = self.ctx.journal
        maps = [(DETECTIONS_FILE, lambda: detections_geojson(self.ctx.detections, grid))]
        if self.plants is not None:
            maps.append((TRUTH_FILE, lambda: truth_geojson(self.plants, grid)))
        for name, document in maps:
            if journal.disk_full:
                journal.write("file_not_written", file=name, error="disk full",
                              time_s=self._now())
                self.files_not_written.append(name)
                continue
            try:
                write_geojson(self.run_dir / name, document())
            except OSError as err:
                journal.write("file_not_written", file=name, error=f"{type(err).__name__}: {err}",
                              time_s=self._now())
            else:
                continue
            self.files_not_written.append(name)

    # ------------------------------------------------------------- live view
    def status(self) -> list[dict]:
        """A snapshot per vehicle for the live display."""
        rows = []
        ctx = self.ctx
        for a in self.agents.values():
            w = a.wind.wind
            rows.append(
                {
                    "vehicle": a.name,
                    "role": a.role,
                    "phase": a.phase,
                    "mode": a.state.flight_mode if a.state else "-",
                    "cell": a.cell,
                    "alt_m": a.alt_rel_m,
                    "battery": a.battery.remaining_frac if a.battery else math.nan,
                    "wind_m_s": math.hypot(*w) if w else math.nan,
                    "failsafe": a.failsafe,
                    "detections": len(ctx.detections.positives()) if ctx else 0,
                    "frames": len(ctx.frames) if ctx else 0,
                    # mission time, from the run's start (a wall clock's is the host's uptime)
                    "time_s": a.clock.now() - self.sim_start,
                }
            )
        return rows
