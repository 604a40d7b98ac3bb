"""``aqr-fly fly MISSION.yaml`` and ``aqr-fly rehearse MISSION.yaml``.

``fly`` flies with the backends the mission file names (the demo's are the built-in
simulator). ``rehearse`` forces a simulator (``--backend sim|mavlink-sim|sitl``) with
the mission's own field, wind and GPS noise, which ``--wind``, ``--gps-sigma`` and
``--seed`` override, ``--fault`` injects faults (in either simulator) and ``--speed``
sets the mavlink-sim's physics speed-up. Both show a live view (rich when
stdout is a terminal, plain progress lines otherwise), end with a summary table and
leave a run folder: ``journal.jsonl``, ``telemetry.csv``, ``dataset/``,
``summary.json``, ``mission.yaml`` (and ``report.html``). Each run gets a new folder
under the mission's ``output`` (``runs/demo/20261213-141502/``, UTC), so a mission can
be flown again; ``--out DIR`` names the folder exactly.

Cheap to import: everything heavy is imported inside ``run``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import json
import math
import re
import shutil
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from aqr_field.atomic_io import write_atomic
from aqr_field.cli.terminal import make_console
from aqr_field.errors import AqrError, ConfigError
from aqr_field.exit_status import exit_status_of
from aqr_field.flight.autopilot_params import sitl_battery_params
from aqr_field.flight.executor import MissionExecutor
from aqr_field.flight.journal import JOURNAL, TELEMETRY, last_battery, read_journal
from aqr_field.flight.run_lock import clear_run_folder, lock_run_folder
from aqr_field.flight.run_summary import summary_table
from aqr_field.mission import load_mission
from aqr_field.perception.frames import FrameSource, scout_frame_source
from aqr_field.readiness import check_ready
from aqr_field.report import write_report
from aqr_field.vehicles.factory import build_fleet
from aqr_field.vehicles.sim import SimVehicle

ROUTES = ("value-coverage", "greedy", "lawnmower")
DEFAULT_IMAGE_SIZE = (1920, 1080)  # SPEC camera
MIN_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX = 32, 8192
FAULT_HELP = (
    "inject a fault (repeatable): gps-jump@T (a 50 m jump for 3 s), link-loss@T[+S] "
    "(S s, default 15), low-battery@T (charge drops to the reserve), gust@T (10 m/s for "
    "8 s), reject:COMMAND[xN] (the next N, default retries+1, COMMANDs refused), "
    "timeout:COMMAND[xN]; add :VEHICLE to aim at one vehicle (default all)"
)


def parse_image_size(text: str) -> tuple[int, int]:
    """``--image-size WIDTHxHEIGHT`` -> (width, height), pixels; ``ConfigError`` otherwise."""

    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m:
        raise ConfigError(f"--image-size: expected WIDTHxHEIGHT like 1920x1080, got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if not (
        MIN_IMAGE_SIDE_PX <= w <= MAX_IMAGE_SIDE_PX and MIN_IMAGE_SIDE_PX <= h <= MAX_IMAGE_SIDE_PX
    ):
        raise ConfigError(
            f"--image-size: {w}x{h} is outside {MIN_IMAGE_SIDE_PX}-{MAX_IMAGE_SIDE_PX} "
            "pixels a side"
        )
    return w, h


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("mission", help="mission YAML file")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="run folder (default: a new UTC-timestamped folder under the mission's output)",
    )
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a killed run in RUN_DIR")
    p.add_argument("--force", action="store_true", help="replace an existing run folder")
    p.add_argument("--route", choices=ROUTES, help="scout route (default: the mission's)")
    p.add_argument(
        "--no-images",
        action="store_true",
        help="simulator: labels and poses only, no rendered pixels (fastest)",
    )
    p.add_argument(
        "--image-size",
        default="x".join(map(str, DEFAULT_IMAGE_SIZE)),
        metavar="WxH",
        help="simulator: rendered image size in pixels (default 1920x1080, the mission "
        "camera; HFOV stays 60 deg, so 16:9 sizes give the same normalised labels)",
    )
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--plain", action="store_true", help="plain progress lines, no live view")
    p.add_argument(
        "--yes",
        action="store_true",
        help="real vehicles (backend: mavsdk): arm what is shown without asking",
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    fly = subparsers.add_parser(
        "fly", help="fly a mission with the backends it names", description=__doc__.split("\n\n")[0]
    )
    _common(fly)
    fly.set_defaults(func=run, rehearse=False)
    reh = subparsers.add_parser(
        "rehearse",
        help="rehearse a mission end to end in simulation",
        description="Fly the mission in a simulator with its own field, wind and GPS noise.",
    )
    _common(reh)
    reh.add_argument(
        "--backend",
        choices=("sim", "mavlink-sim", "sitl"),
        default="sim",
        help="simulator: in-process (sim), the sim behind MAVLink flown by "
        "MAVSDK (mavlink-sim), or an external PX4 SITL (sitl)",
    )
    reh.add_argument("--wind", type=float, metavar="M_S", help="mean wind speed, m/s")
    reh.add_argument("--gps-sigma", type=float, metavar="M", help="GPS white noise, m per axis")
    reh.add_argument("--seed", type=int, metavar="N", help="simulation seed")
    reh.add_argument("--fault", action="append", default=[], metavar="SPEC", help=FAULT_HELP)
    reh.add_argument(
        "--speed",
        type=float,
        metavar="K",
        help="mavlink-sim: sim seconds per wall second (default 4; 0.1-20); the in-process "
        "sim runs as fast as the CPU allows",
    )
    reh.set_defaults(func=run, rehearse=True)


# ----------------------------------------------------------------------------- input
def _overridden(mission: Any, args: argparse.Namespace) -> Any:
    """The mission with ``rehearse``'s --wind / --gps-sigma / --seed applied."""

    sim = mission.sim
    if args.wind is not None:
        if not 0.0 <= args.wind <= 25.0:
            raise ConfigError(f"--wind: {args.wind} m/s is outside 0-25 m/s")
        sim = sim.model_copy(update={"wind": sim.wind.model_copy(update={"mean_m_s": args.wind})})
    if args.gps_sigma is not None:
        if not 0.0 <= args.gps_sigma <= 50.0:
            raise ConfigError(f"--gps-sigma: {args.gps_sigma} m is outside 0-50 m")
        gps = mission.simulated_gps().model_copy(update={"sigma_m": args.gps_sigma})
        sim = sim.model_copy(update={"gps": gps})
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError(f"--seed: {args.seed} must be 0 or more")
        sim = sim.model_copy(update={"seed": args.seed})
    out = mission.model_copy(update={"sim": sim})
    out._source = mission.source
    return out


_FAULT = re.compile(
    r"^(?P<kind>gps-jump|link-loss|low-battery|gust)@(?P<t>\d+(\.\d*)?)(\+(?P<d>\d+(\.\d*)?))?"
    r"(:(?P<veh>[\w.\-]+))?$|^(?P<cmd_kind>reject|timeout):(?P<cmd>[a-z]+)(x(?P<n>\d+))?"
    r"(:(?P<cveh>[\w.\-]+))?$"
)
COMMANDS = ("arm", "takeoff", "goto", "speed", "gimbal", "capture", "hold", "rtl", "land")


def parse_faults(specs: list[str], mission: Any) -> list[dict]:
    """``--fault`` strings to fault records; ``ConfigError`` names a bad one."""

    names = [v.name for v in mission.vehicles]
    out = []
    for spec in specs:
        m = _FAULT.match(spec)
        if not m:
            raise ConfigError(f"--fault {spec!r}: not a fault spec; {FAULT_HELP}")
        veh = m.group("veh") or m.group("cveh")
        if veh is not None and veh not in names:
            raise ConfigError(
                f"--fault {spec!r}: no vehicle {veh!r} (vehicles: {', '.join(names)})"
            )
        targets = [veh] if veh else names
        if m.group("kind"):
            d = m.group("d")
            out.append(
                {
                    "kind": m.group("kind"),
                    "t": float(m.group("t")),
                    "duration": None if d is None else float(d),
                    "vehicles": targets,
                }
            )
        else:
            if m.group("cmd") not in COMMANDS:
                raise ConfigError(f"--fault {spec!r}: command must be one of {', '.join(COMMANDS)}")
            n = int(m.group("n")) if m.group("n") else mission.safety.command_retries + 1
            out.append(
                {
                    "kind": m.group("cmd_kind"),
                    "command": m.group("cmd"),
                    "n": n,
                    "vehicles": targets,
                }
            )
    return out


def _sim_speed(args: argparse.Namespace, backend: str | None) -> float | None:
    """``rehearse --speed``, checked: mavlink-sim only, within the sim's range."""

    speed = getattr(args, "speed", None)
    if speed is None:
        return None
    # lazy: mavlink_fleet loads the mavsdk native binding, which only MAVLink flights need
    from aqr_field.vehicles.mavlink_fleet import MAX_SIM_SPEED, MIN_SIM_SPEED

    if backend != "mavlink-sim":
        raise ConfigError(
            "--speed: only --backend mavlink-sim runs at a set speed (the in-process sim "
            "runs as fast as it can; PX4 SITL takes PX4_SIM_SPEED_FACTOR)"
        )
    if not MIN_SIM_SPEED <= speed <= MAX_SIM_SPEED:
        raise ConfigError(f"--speed: {speed:g} is outside {MIN_SIM_SPEED:g}-{MAX_SIM_SPEED:g}")
    return speed


def _check_faults_fit(faults: list[dict], backend: str | None) -> None:
    """Refuse faults the chosen backend cannot show, before anything is started."""

    if not faults:
        return
    if backend not in ("sim", "mavlink-sim"):
        raise ConfigError("--fault: only the simulators (--backend sim or mavlink-sim) take faults")
    if backend == "mavlink-sim":
        # lazy: mavlink_fleet loads the mavsdk native binding, which only MAVLink flights need
        from aqr_field.vehicles.mavlink_fleet import check_mavlink_faults

        check_mavlink_faults(faults)


def apply_faults(fleet: Any, faults: list[dict], mission: Any) -> None:
    """Schedule parsed faults in the fleet's simulator (in-process, or behind MAVLink)."""

    if faults and fleet.server is not None:
        # lazy: mavlink_fleet loads the mavsdk native binding, which only MAVLink flights need
        from aqr_field.vehicles.mavlink_fleet import apply_mavlink_faults

        apply_mavlink_faults(fleet, faults, mission)
        return
    if faults and fleet.runner is None:
        raise ConfigError("--fault: only the simulators (--backend sim or mavlink-sim) take faults")
    for f in faults:
        if f["kind"] == "gust":  # one wind field for the whole world
            fleet.world.wind.add_gust(
                f["t"], f["duration"] or 8.0, 10.0, mission.sim.wind.direction_deg
            )
            continue
        for name in f["vehicles"]:
            v = fleet.vehicles[name]
            drone = fleet.world.vehicles[name]
            kind = f["kind"]
            if kind == "gps-jump":
                drone.gps.add_glitch(f["t"], f["duration"] or 3.0, (50.0, 0.0, 0.0))
            elif kind == "link-loss":
                v.faults.link_loss.append((f["t"], f["duration"] or 15.0))
            elif kind == "low-battery":
                to = mission.battery.reserve_frac
                fleet.world.schedule(f["t"], lambda d=drone, to=to: d.battery.inject_drop(to))
            elif kind == "reject":
                v.faults.reject[f["command"]] = f["n"]
            elif kind == "timeout":
                v.faults.time_out[f["command"]] = f["n"]


def _scout_frames(mission: Any, fleet: Any) -> FrameSource | None:
    """The scout camera of a ``model`` mission (the sim's renderer, or OpenCV's capture)."""
    if mission.scout.detector != "model":
        return None
    scout = mission.vehicle_for("scout").name
    heading = mission.grid_map().heading_deg
    return scout_frame_source(
        mission,
        world=fleet.world,
        drone_name=scout,
        row_heading_deg=heading,
    )


def _fresh_run_folder(output: Any, rehearse: bool):
    """A new folder per run under the mission's ``output``: ``20261213-141502`` (UTC),
    ``-rehearsal`` for a rehearsal, ``-2``, ``-3``... when that second is taken.

    Created here (``mkdir`` without ``exist_ok``), so two runs started in the same
    second never share one.
    """


    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    stamp += "-rehearsal" if rehearse else ""
    try:
        output.mkdir(parents=True, exist_ok=True)
        for n in range(1, 1000):
            run_dir = output / (stamp if n == 1 else f"{stamp}-{n}")
            try:
                run_dir.mkdir()
            except FileExistsError:
                continue
            return run_dir
    except OSError as err:
        raise ConfigError(f"output: cannot make a run folder under {output}: {err}") from None
    raise ConfigError(f"{output}: a thousand runs started this second; pass --out DIR")


def _run_folder(args: argparse.Namespace, mission: Any):
    """The run folder, checked, and its lock: never overwrite a run without --resume or
    --force, never resume or replace a run another aqr-fly is still writing.

    ``(None, None)`` without ``--out``: that run gets a fresh folder under the mission's
    ``output``; ``lock`` is None for a folder not made yet.
    """


    if args.resume:
        run_dir = Path(args.resume)
        if not (run_dir / JOURNAL).is_file():
            raise ConfigError(f"--resume {run_dir}: no {JOURNAL} there; nothing to resume")
        if args.force:
            raise ConfigError("--resume and --force: pick one (continue the run, or replace it)")
        return run_dir, lock_run_folder(run_dir, "not resuming it")
    if not args.out:
        return None, None  # a fresh folder, made once the fleet is built (bad input writes nothing)
    run_dir = Path(args.out)
    above = next(p for p in run_dir.absolute().parents if p.exists())
    if not run_dir.exists() and not above.is_dir():
        raise ConfigError(f"--out {run_dir}: {above} is a file, not a folder")
    if run_dir.exists() and (run_dir.is_file() or any(run_dir.iterdir())):
        if not args.force:
            raise ConfigError(
                f"{run_dir}: run folder exists; pass --resume {run_dir} to "
                "continue it or --force to replace it"
            )
        if not (run_dir / JOURNAL).is_file():
            raise ConfigError(
                f"--force: {run_dir} is not a run folder (no {JOURNAL}); not deleting it"
            )
        lock = lock_run_folder(run_dir, "--force: not deleting it")
        clear_run_folder(run_dir)
        return run_dir, lock
    return run_dir, None


def _discard_if_nothing_armed(run_dir: Path) -> None:
    """Remove the run folder this run made when it failed before any drone armed (no
    autopilot heard, preflight refused): there is no flight to keep, and the retry with
    the same ``--out`` is then not refused for a folder that holds none."""
    try:
        events = read_journal(run_dir / JOURNAL) if (run_dir / JOURNAL).exists() else []
    except OSError:
        return
    if not any(e.get("ev") == "armed" for e in events):
        shutil.rmtree(run_dir, ignore_errors=True)


# ----------------------------------------------------------------------------- display
def _percent(fraction: float) -> str:
    """``47%``, or ``-`` before the first battery reading (NaN)."""
    return f"{fraction:.0%}" if math.isfinite(fraction) else "-"


class _Display:
    """Live rich table on a terminal; otherwise a line per phase change and per minute."""

    def __init__(self, executor: Any, live: bool):
        self.executor = executor
        self.live = live
        self._phases: dict[str, str] = {}
        self._next_line = 0.0

    def _table(self):

        t = Table(title="aqr-fly", expand=False)
        for col in (
            "vehicle",
            "phase",
            "mode",
            "cell",
            "alt m",
            "detections",
            "frames",
            "battery",
            "wind m/s",
            "sim s",
        ):
            t.add_column(col)
        for r in self.executor.status():
            cell = "-" if r["cell"] is None else f"{r['cell'][0]},{r['cell'][1]}"
            phase = r["phase"] + (f" [red]({r['failsafe']})[/]" if r["failsafe"] else "")
            t.add_row(
                r["vehicle"],
                phase,
                r["mode"],
                cell,
                f"{r['alt_m']:.1f}",
                str(r["detections"]) if r["role"] != "capture" else "-",
                str(r["frames"]) if r["role"] != "scout" else "-",
                _percent(r["battery"]),
                f"{r['wind_m_s']:.1f}" if r["wind_m_s"] == r["wind_m_s"] else "-",
                f"{r['time_s']:.0f}",
            )
        return t

    def _lines(self) -> None:
        for r in self.executor.status():
            changed = self._phases.get(r["vehicle"]) != r["phase"]
            if changed or r["time_s"] >= self._next_line:
                self._phases[r["vehicle"]] = r["phase"]
                cell = "-" if r["cell"] is None else f"{r['cell'][0]},{r['cell'][1]}"
                print(
                    f"[{r['time_s']:7.1f} s] {r['vehicle']:>8}: {r['phase']:<9} cell {cell:<5} "
                    f"alt {r['alt_m']:5.1f} m  detections {r['detections']:4d}  frames "
                    f"{r['frames']:4d}  battery {_percent(r['battery'])}",
                    flush=True,
                )
        times = [r["time_s"] for r in self.executor.status()]
        if times and max(times) >= self._next_line:
            self._next_line = max(times) + 60.0

    async def run(self) -> None:

        if not self.live:
            while True:
                if self.executor.agents:
                    self._lines()
                await asyncio.sleep(0.5)

        with Live(self._table(), refresh_per_second=4, transient=False) as live:
            while True:
                await asyncio.sleep(0.25)
                live.update(self._table())


# ----------------------------------------------------------------------------- confirm
def confirm_vehicles(rows: list[dict], *, yes: bool, console: Console) -> bool:
    """Show what will fly; True to arm it: ``--yes``, or a "y" typed at a terminal.

    Without ``--yes`` and without a terminal to ask on, nothing is armed.
    """
    table = Table(title="about to arm")
    columns = ("vehicle", "role", "connection", "sysid", "autopilot", "type", "from field")
    for col in (*columns, "battery"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["vehicle"],
            r["role"],
            str(r["connection"]),
            str(r.get("sysid", "-")),
            str(r.get("autopilot", "-")),
            str(r.get("vehicle_type", "-")),
            f"{r['distance_from_field_m']:.0f} m",
            f"{r['battery']:.0%}",
        )
    console.print(table)
    if yes:
        return True
    if not sys.stdin.isatty():
        raise ConfigError("real vehicles: pass --yes to arm them without a terminal to ask on")
    return console.input("arm and fly these vehicles? [y/N] ").strip().lower() in ("y", "yes")


# ----------------------------------------------------------------------------- run
def run(args: argparse.Namespace) -> int:
    """Fly or rehearse; the run folder's lock is held to the end, however it ends."""
    with contextlib.ExitStack() as held:
        return _run(args, held)


def _run(args: argparse.Namespace, held: contextlib.ExitStack) -> int:



    # everything a user can get wrong is checked here, before any vehicle is built
    size = parse_image_size(args.image_size)
    mission = load_mission(args.mission)
    if args.rehearse:
        mission = _overridden(mission, args)
    faults = parse_faults(args.fault, mission) if args.rehearse else []
    simulated = args.rehearse or any(v.backend == "sim" for v in mission.vehicles)
    ready = check_ready(mission, route=args.route, simulated=simulated)  # as `check` runs it
    package = ready.package
    for note in ready.warnings:
        print(f"warning: {note}", file=sys.stderr)
    backend = args.backend if args.rehearse else None
    _check_faults_fit(faults, backend)
    speed = _sim_speed(args, backend)
    run_dir, run_lock = _run_folder(args, mission)
    made_here = not args.resume and (run_dir is None or not run_dir.exists())
    if run_lock is not None:
        held.callback(run_lock.release)

    # a resumed simulation's drones keep the charge they had when the run stopped
    charge = last_battery(run_dir / TELEMETRY) if args.resume else None
    fleet = build_fleet(
        mission, backend, images=not args.no_images, sim_speed=speed, battery_frac=charge
    )
    for vehicle in fleet.vehicles.values():
        if isinstance(vehicle, SimVehicle):
            vehicle.set_image_size(*size)
    try:
        apply_faults(fleet, faults, mission)
        scout_frames = _scout_frames(mission, fleet)
        if run_dir is None:
            run_dir = _fresh_run_folder(mission.resolve(mission.output), args.rehearse)
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--out {run_dir}: cannot make the run folder "
                              f"({err.strerror or err})") from None
        if run_lock is None:
            held.callback(lock_run_folder(run_dir, "not flying into it").release)
    except BaseException:  # nothing has flown: stop the sim autopilots before reporting
        asyncio.run(fleet.close())
        raise
    if mission.source is not None and not (run_dir / "mission.yaml").exists():
        write_atomic(run_dir / "mission.yaml", mission.source.read_bytes())
    executor = MissionExecutor(
        mission,
        package,
        fleet.vehicles,
        run_dir,
        plants=fleet.plants,
        route=args.route,
        resume=bool(args.resume),
        camera=fleet.camera,
        # PX4 SITL's battery drains over 60 s to 50 % and stays there unless told otherwise
        extra_params=sitl_battery_params(mission) if fleet.backend == "sitl" else None,
        scout_frames=scout_frames,
    )
    live = sys.stdout.isatty() and not args.plain
    console = make_console()
    if not args.rehearse and any(v.backend == "mavsdk" for v in mission.vehicles):
        executor.confirm = lambda rows: confirm_vehicles(rows, yes=args.yes, console=console)
    console.print(f"run folder: {run_dir}", soft_wrap=True)

    async def main() -> dict:
        display = asyncio.create_task(_Display(executor, live).run())
        try:
            return await executor.run()
        finally:
            display.cancel()
            await asyncio.gather(display, return_exceptions=True)
            await fleet.close()

    try:
        summary = asyncio.run(main())
    except BaseException:
        if made_here:
            _discard_if_nothing_armed(run_dir)
        raise
    summary["backend"] = fleet.backend
    w, g = mission.sim.wind, mission.simulated_gps()
    summary["sim"] = (
        {
            "seed": mission.sim.seed,
            "wind_m_s": w.mean_m_s,
            "wind_from_deg": w.direction_deg,
            "gps_sigma_m": g.sigma_m,
            "gps_bias_sigma_m": g.bias_sigma_m,
            "gps_fix_type": mission.simulated_fix_type(),
            "faults": args.fault if args.rehearse else [],
            "speed": fleet.server.speed if fleet.server is not None else None,
        }
        if fleet.world is not None
        else None
    )
    summary["mission_file"] = str(mission.source) if mission.source else None
    try:  # the journal's reserve, freed at its close, holds it on a full disk
        write_atomic(run_dir / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    except OSError as err:
        summary["disk_full"] |= err.errno == errno.ENOSPC
        console.print(f"summary.json not written: {err.strerror or err}")
    console.print(summary_table(summary))
    if not args.no_report and not summary["disk_full"]:

        try:  # the flight is over and recorded: a report problem must not fail the run
            console.print(f"report: {write_report(run_dir, mission=mission)}")
        except (AqrError, OSError) as err:
            console.print(f"report not written: {err}")
    console.print(f"run folder: {run_dir}", soft_wrap=True)
    if summary.get("disk_full"):
        print(f"disk full: {run_dir} is incomplete ({summary['frames_dropped']} frames dropped, "
              f"{summary['telemetry_rows_lost']} telemetry rows lost); every drone landed, the "
              "journal holds the rest of the run", file=sys.stderr)
    return int(exit_status_of(summary))  # the table in docs/vehicles.md
