"""``aqr-fly sim serve``: the built-in kinematic sim as PX4-like MAVLink autopilots on UDP.

Each drone sends to ``HOST:PORT`` as PX4 SITL does, so MAVSDK connects with
``udpin://0.0.0.0:PORT`` (QGroundControl or MAVProxy on the same port work too).
Several drones: ``--count N`` (sysids and ports counting up from ``--sysid`` and
``--port``) in one world, or several ``sim serve`` processes on different ports.
"""

from __future__ import annotations

import argparse
import math
import socket
import time

from aqr_field.cli.argtypes import number_between, whole_number
from aqr_field.errors import ConfigError
from sim_backend.mavlink_autopilot import COMMAND_NAMES, MavlinkSimServer
from sim_backend.mavlink_params import PX4_PARAMS, ParamStore
from sim_backend.wind import Wind
from sim_backend.world import World

DEFAULT_LAT, DEFAULT_LON, DEFAULT_ALT = -20.5400, -47.4010, 1000.0  # the demo field's corner
FAULT_FLAGS = (  # scheduled faults, AT in simulated seconds since start
    ("--link-loss", "AT:SECONDS", "drop the link for SECONDS (wall clock) at sim time AT"),
    ("--gps-glitch", "AT:METRES", "GPS fixes jump METRES east for 10 s from sim time AT"),
    ("--battery-drop", "AT:PERCENT", "battery falls to PERCENT at sim time AT"),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser(
        "sim", help="run the built-in simulator as MAVLink autopilots (for MAVSDK, QGC)"
    )
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    p = sim_sub.add_parser(
        "serve",
        help="serve simulated PX4 quadrotors over MAVLink/UDP until interrupted",
        description="Fly simulated quadrotors behind PX4-like MAVLink endpoints. Each sends "
        "to HOST:PORT; connect MAVSDK with udpin://0.0.0.0:PORT. Fault options take "
        "AT (simulated seconds since start) and a value.",
    )
    p.add_argument("--sysid", type=whole_number(1, 254), default=1,
        help="MAVLink system ID (default: %(default)s)")
    p.add_argument("--port", type=whole_number(1, 65535), default=14540,
        help="client UDP port (default: %(default)s)")
    p.add_argument("--host", default="127.0.0.1", help="client address (default: %(default)s)")
    p.add_argument(
        "--bind",
        default="127.0.0.1",
        help="local address the autopilot listens on (127.0.0.1: this machine only; "
        "0.0.0.0 opens it to the network, for a --host elsewhere; default: %(default)s)",
    )
    p.add_argument("--count", type=whole_number(1, 16), default=1,
        help="drones to serve (default: %(default)s)")
    p.add_argument("--lat", type=number_between(-90, 90), default=DEFAULT_LAT,
        help="home latitude (default: %(default)s)")
    p.add_argument(
        "--lon", type=number_between(-180, 180), default=DEFAULT_LON,
            help="home longitude (default: %(default)s)"
    )
    p.add_argument(
        "--alt", type=number_between(-500, 9000), default=DEFAULT_ALT,
            help="ground altitude AMSL, m (default: %(default)s)"
    )
    p.add_argument(
        "--spacing", type=number_between(0, 1000), default=5.0,
            help="metres between homes (default: %(default)s)"
    )
    p.add_argument(
        "--speed", type=number_between(0.01, 100), default=1.0,
            help="sim speed x wall clock (default: %(default)s)"
    )
    p.add_argument(
        "--seed", type=whole_number(0), default=0,
            help="random seed of wind and GPS noise (default: %(default)s)"
    )
    p.add_argument("--wind", type=number_between(0, 30), default=0.0,
        help="mean wind, m/s (default: %(default)s)")
    p.add_argument(
        "--wind-from", type=number_between(0, 360), default=270.0,
            help="wind from bearing, deg (default: %(default)s)"
    )
    p.add_argument("--gusts", type=number_between(0, 10), default=0.0,
        help="gust sigma, m/s (default: %(default)s)")
    p.add_argument("--gps-sigma", type=number_between(0, 50), default=1.0,
        help="GPS noise, m (default: %(default)s)")
    p.add_argument("--no-gimbal", action="store_true", help="drones without a pitch gimbal")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        type=_param,
        help="PX4 parameter, e.g. COM_DL_LOSS_T=5 (repeatable)",
    )
    p.add_argument("--duration", type=number_between(0, 1e6), default=None,
        help="stop after S s (default: run until interrupted)")
    for flag, metavar, meaning in FAULT_FLAGS:
        p.add_argument(
            flag, type=_fault, action="append", default=[], metavar=metavar, help=meaning
        )
    p.add_argument(
        "--deny",
        action="append",
        default=[],
        metavar="COMMAND",
        help="answer COMMAND (arm, takeoff, land, rtl, set-mode, goto, speed, gimbal) with DENIED",
    )
    p.set_defaults(func=run)
    sim.set_defaults(func=lambda args: sim.print_help() or 2)




def _fault(text: str) -> tuple[float, float]:
    parts = text.split(":")
    try:
        at, value = (float(x) for x in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AT:VALUE (two numbers), got '{text}'") from None
    if not (math.isfinite(at) and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"AT and VALUE must be finite numbers, got '{text}'")
    if at < 0 or value < 0:
        raise argparse.ArgumentTypeError(f"AT and VALUE must not be negative, got '{text}'")
    return at, value


def _param(text: str) -> tuple[str, float]:

    name, _, value = text.partition("=")
    known = {spec.name for spec in PX4_PARAMS}
    if name not in known:
        raise argparse.ArgumentTypeError(
            f"unknown parameter '{name}' (known: {', '.join(sorted(known))})"
        )
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: expected a number, got '{value}'") from None
    try:  # PX4's own range for it
        ParamStore({name: number})
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return name, number


def run(args: argparse.Namespace) -> int:

    for name in args.deny:
        if name not in COMMAND_NAMES:
            raise ConfigError(
                f"--deny: unknown command '{name}' (one of {', '.join(COMMAND_NAMES)})"
            )
    last = args.count - 1  # drone i is system sysid + i, sending to port + i
    if args.sysid + last > 254:
        raise ConfigError(f"--sysid {args.sysid} --count {args.count}: the last drone would be "
                          f"system {args.sysid + last}; MAVLink system ids end at 254")
    if args.port + last > 65535:
        raise ConfigError(f"--port {args.port} --count {args.count}: the last drone would send "
                          f"to port {args.port + last}; UDP ports end at 65535")
    try:  # a mistyped address sent every datagram nowhere, silently
        socket.getaddrinfo(args.host, args.port, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError as err:
        raise ConfigError(f"--host {args.host}: not an address this machine can send to "
                          f"({err.strerror or err})") from None
    world = World(args.lat, args.lon, args.alt, seed=args.seed)
    world.wind = Wind(args.wind, args.wind_from, gust_sigma_m_s=args.gusts, rng=world.rng(0))
    server = MavlinkSimServer(world, speed=args.speed)
    params = dict(args.param)
    for i in range(args.count):
        drone = world.add_vehicle(
            f"drone{args.sysid + i}",
            (i * args.spacing, 0.0, 0.0),
            gps_sigma_m=args.gps_sigma,
            gps_bias_sigma_m=1.5 * args.gps_sigma,
        )
        try:
            endpoint = server.add_vehicle(
                drone, args.sysid + i, args.port + i, args.host, not args.no_gimbal, params,
                bind=args.bind,
            )
        except OSError as err:
            raise ConfigError(f"--bind {args.bind}: cannot listen there: {err}") from None
        for name in args.deny:
            endpoint.deny_command(name)
        for at, seconds in args.link_loss:
            server.at_sim_time(at, lambda e=endpoint, s=seconds: e.lose_link(s))
        for at, metres in args.gps_glitch:
            server.at_sim_time(at, lambda e=endpoint, m=metres: e.gps_glitch(m))
        for at, percent in args.battery_drop:
            server.at_sim_time(at, lambda e=endpoint, p=percent: e.battery_drop(p))
        lat, lon, alt = world.to_geodetic(*drone.home)
        print(
            f"sim autopilot sysid {endpoint.sysid} ({drone.name}, PX4 quadrotor) home "
            f"{lat:.6f}, {lon:.6f}, {alt:.1f} m: sending to {args.host}:{endpoint.target[1]}; "
            f"connect MAVSDK with udpin://0.0.0.0:{endpoint.target[1]}",
            flush=True,
        )
    server.start()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    seen = {e.sysid: (0, "") for e in server.endpoints}
    try:
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
            if server.error is not None:
                raise ConfigError(f"simulator stopped: {server.error}")
            for e in server.endpoints:
                n_texts, mode = seen[e.sysid]
                for text in e.status_texts[n_texts:]:
                    print(f"sysid {e.sysid}: {text}", flush=True)
                shown = e.shown_mode()  # what the heartbeat says, as a GCS sees it
                if shown != mode:
                    state = "armed" if e.vehicle.armed else "disarmed"
                    print(f"sysid {e.sysid}: mode {shown} ({state})", flush=True)
                seen[e.sysid] = (len(e.status_texts), shown)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0
