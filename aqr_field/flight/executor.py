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
import time
from pathlib import Path

from aqr_field.dataset.layout import read_index
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.errors import AqrError, ConfigError, MissionError, VehicleError
from aqr_field.field.camera import Camera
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
)
from aqr_field.flight.run_summary import summarise
from aqr_field.flight.scout_phase import map_oracle_detections, run_scout
from aqr_field.mission import Mission
from aqr_field.planning.orbit import PlantMap
from aqr_field.policy.package import PolicyPackage
from aqr_field.vehicles.base import Vehicle

__all__ = ["MissionExecutor", "preflight_plan"]

MIN_ARM_BATTERY_MARGIN = 0.10  # above the reserve, or the vehicle does not take off
CONNECT_TIMEOUT_S = 30.0


def preflight_plan(mission: Mission, package: PolicyPackage) -> list[str]:
    """Problems with flying ``mission`` with ``package``, before anything connects or arms."""
    problems = []
    grid, fence = mission.grid_map(), mission.geofence_area()
    q = package.qtable
    if (q.cols, q.rows) != (grid.cols, grid.rows):
        problems.append(
            f"policy: the Q-table is {q.cols}x{q.rows}, the mission grid {grid.cols}x{grid.rows}"
        )
        return problems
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
        self.agents: dict[str, FlightAgent] = {}
        self.ctx: RunContext | None = None
        self.interrupted = False
        self.wall_start = time.monotonic()
        self.sim_start = 0.0
        self.recovered_frames = 0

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
                )
                self.recovered_frames += 1
        return journal, writer, state

    async def _preflight(self, journal: Journal) -> None:
        problems = preflight_plan(self.mission, self.package)
        if problems:
            raise MissionError(problems)
        grid, fence = self.mission.grid_map(), self.mission.geofence_area()
        telemetry = TelemetryCsv(self.run_dir / TELEMETRY)
        self._telemetry = telemetry
        for spec in self.mission.vehicles:
            vehicle = self.vehicles[spec.name]
            agent = FlightAgent(vehicle, spec.role, self.mission, grid, fence, journal, telemetry)
            self.agents[spec.name] = agent
        await asyncio.gather(*(a.start(CONNECT_TIMEOUT_S) for a in self.agents.values()))
        reserve = self.mission.battery.reserve_frac
        for agent in self.agents.values():
            e, n = agent.home_enu
            if not fence.contains_enu(e, n, 0.0):
                raise VehicleError(
                    f"{agent.name}: home ({e:.1f}, {n:.1f}) m is outside the "
                    "geofence; move the vehicle or the fence"
                )
            if agent.battery.remaining_frac < reserve + MIN_ARM_BATTERY_MARGIN:
                raise VehicleError(
                    f"{agent.name}: battery {agent.battery.remaining_frac:.0%} is "
                    f"below the reserve {reserve:.0%} + "
                    f"{MIN_ARM_BATTERY_MARGIN:.0%}; not arming"
                )
            if agent.gps_info is not None and agent.gps_info.fix_type < 3:
                raise VehicleError(f"{agent.name}: no 3-D GPS fix")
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

    def _sim_settings(self) -> dict:
        """The simulator settings a resumed run must share (the same field and noise)."""
        sim = self.mission.sim
        return {"seed": sim.seed, "wind_m_s": sim.wind.mean_m_s, "gps_sigma_m": sim.gps.sigma_m}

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
        except (CommandFailed, VehicleError) as err:
            self.ctx.journal.write(
                "abort", vehicle=agent.name, error=str(err), time_s=self._now(), phase=agent.phase
            )
            if agent.in_air:
                name = "stuck" if isinstance(err, FlightStuck) else "command"
                agent.trigger(name, "rtl", str(err))
            else:
                with contextlib.suppress(AqrError):
                    await agent.vehicle.disarm()
                agent.phase = "aborted on the ground"
        finally:
            guard.cancel()
            if agent.role in ("scout", "both"):
                self.ctx.coordinator.scout_done()
        if agent.failsafe is not None:
            await agent.finish_failsafe()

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
        agent.trigger(
            "flight_time",
            "rtl" if agent.in_air else "disarm",
            f"still flying the mission after {limit_s:g} s (the battery's capacity): "
            "a wait is stuck; return and land",
        )

    def interrupt(self) -> None:
        """Ctrl-C: every airborne vehicle returns and lands; the run then ends normally."""
        if self.interrupted:
            return
        self.interrupted = True
        for agent in self.agents.values():
            if agent.in_air:
                agent.trigger("interrupt", "rtl", "Ctrl-C: return and land")
            elif agent.state is not None and agent.state.armed:
                agent.trigger("interrupt", "disarm", "Ctrl-C before the climb: disarm")
            elif agent.mission_task is not None and not agent.mission_task.done():
                agent.failsafe = "interrupt"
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
        )
        for cell, plants in state.detections:  # the scout's tally so far, for the ranking
            coordinator.add_detections(plants, None if cell is None else tuple(cell))
            map_oracle_detections(coordinator.detections, self.plants, plants, 0.0)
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
            detections=coordinator.detections,
        )
        if self.mission.capture.policy == "planner":  # orbits are journalled by map plant
            coordinator.visited.update({p: "resumed" for p in state.orbited})
        loop = asyncio.get_running_loop()
        installed = False
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(signal.SIGINT, self.interrupt)
            installed = True
        try:
            await self._preflight(journal)
            await asyncio.gather(*(self._fly(a) for a in self.agents.values()))
            summary = summarise(self)
            journal.write("run_end", time_s=self._now(), summary=summary)
            return summary
        finally:
            if installed:
                loop.remove_signal_handler(signal.SIGINT)
            for agent in self.agents.values():
                await agent.stop()
            if getattr(self, "_telemetry", None) is not None:
                self._telemetry.close()
            writer.close()
            journal.close()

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
                    "detections": len(ctx.coordinator.detected) if ctx else 0,
                    "frames": len(ctx.frames) if ctx else 0,
                    "time_s": a.clock.now(),
                }
            )
        return rows
