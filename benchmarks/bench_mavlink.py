"""Command latency through the real MAVSDK client over loopback MAVLink, against two baselines.

Measures, in one run:

- time from ``first_autopilot`` (``MavsdkVehicle.connect`` returning) to ready
  (GPS fix, home, armable) and to armed;
- the per-goto command round trip (``goto_location`` -> DO_REPOSITION -> COMMAND_ACK)
  through MAVSDK, median and p95 over ``--gotos`` commands;
- baseline 1: a bare pymavlink COMMAND_INT DO_REPOSITION -> COMMAND_ACK round trip to the
  same sim autopilot (what the MAVLink link itself costs);
- baseline 2: the in-process sim backend's ``goto`` (no MAVLink at all), wall time.

Run: ``python benchmarks/bench_mavlink.py [--gotos 100] [--speed 4]``
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time

import numpy as np
from pymavlink import mavutil

from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle
from aqr_field.vehicles.sim import SimWorldRunner
from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World

ORIGIN = (-20.5400, -47.4010, 1000.0)
M = mavutil.mavlink


def summary(samples_s: list[float]) -> tuple[float, float]:
    """(median, p95) in milliseconds."""
    ms = np.asarray(samples_s) * 1000.0
    return float(np.median(ms)), float(np.percentile(ms, 95))


def targets(world: World, n: int) -> list[tuple[float, float]]:
    """Alternating goto targets 10 m apart, so every command is a real reposition."""
    return [world.to_geodetic(10.0 * (i % 2), 10.0, 10.0)[:2] for i in range(n)]


async def mavsdk_run(gotos: int, speed: float) -> dict[str, object]:
    world = World(*ORIGIN, seed=0)
    server = MavlinkSimServer(world, speed=speed)
    port = free_udp_port()
    server.add_vehicle(world.add_vehicle("bench"), sysid=1, port=port)
    with server:
        v = MavsdkVehicle("bench", f"udpin://127.0.0.1:{port}")
        t0 = time.perf_counter()
        await v.connect(timeout_s=10)
        t_autopilot = time.perf_counter()
        await v.wait_ready(timeout_s=20)
        t_ready = time.perf_counter()
        await v.arm()
        t_armed = time.perf_counter()
        await v.takeoff(10.0)
        async for fix in v.position_stream():
            if fix.alt_rel_m > 8.0:
                break
        rtt = []
        for lat, lon in targets(world, gotos):
            t = time.perf_counter()
            await v.goto(lat, lon, 10.0, 0.0)
            rtt.append(time.perf_counter() - t)
        await v.close()
        raw = raw_pymavlink_rtt(server, port, world, gotos)
    return {
        "connect_s": t_autopilot - t0,
        "ready_s": t_ready - t_autopilot,
        "armed_s": t_armed - t_autopilot,
        "arm_rtt_s": t_armed - t_ready,
        "goto": rtt,
        "raw": raw,
    }


def raw_pymavlink_rtt(server: MavlinkSimServer, port: int, world: World, n: int) -> list[float]:
    """DO_REPOSITION -> COMMAND_ACK with pymavlink alone, on a fresh port to the same drone."""
    endpoint = server.endpoints[0]
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
    alt_amsl = ORIGIN[2] + 10.0
    samples = []
    for lat, lon in targets(world, n):
        t = time.perf_counter()
        gcs.mav.command_int_send(
            endpoint.sysid,
            1,
            M.MAV_FRAME_GLOBAL_INT,
            M.MAV_CMD_DO_REPOSITION,
            0,
            0,
            -1,
            1,
            0,
            0.0,
            int(lat * 1e7),
            int(lon * 1e7),
            alt_amsl,
        )
        while True:
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
            if ack is None or ack.command == M.MAV_CMD_DO_REPOSITION:
                break
        samples.append(time.perf_counter() - t)
    gcs.close()
    return samples


async def in_process_run(gotos: int) -> list[float]:
    world = World(*ORIGIN, seed=0)
    world.add_vehicle("bench")
    runner = SimWorldRunner(world)
    v = runner.vehicle("bench")
    await v.connect(timeout_s=1)
    await v.wait_ready(timeout_s=5)
    await v.arm()
    await v.takeoff(10.0)
    await v.clock.sleep(10.0)
    samples = []
    for lat, lon in targets(world, gotos):
        t = time.perf_counter()
        await v.goto(lat, lon, 10.0, 0.0)
        samples.append(time.perf_counter() - t)
    await runner.stop()
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gotos", type=int, default=100, help="goto commands to time (100)")
    parser.add_argument("--speed", type=float, default=4.0, help="sim speed factor (4)")
    args = parser.parse_args()
    mav = asyncio.run(mavsdk_run(args.gotos, args.speed))
    local = asyncio.run(in_process_run(args.gotos))
    med, p95 = summary(mav["goto"])
    raw_med, raw_p95 = summary(mav["raw"])
    loc_med, loc_p95 = summary(local)
    print(f"MAVSDK over loopback UDP, sim speed x{args.speed:g}, {args.gotos} gotos")
    print(f"  first_autopilot -> ready (fix, home, armable): {mav['ready_s']:.2f} s")
    print(
        f"  first_autopilot -> armed:                      {mav['armed_s']:.2f} s "
        f"(arm command itself {mav['arm_rtt_s'] * 1000:.1f} ms)"
    )
    print(f"{'goto round trip':<40}{'median ms':>10}{'p95 ms':>10}{'ratio':>8}")
    print(f"{'MavsdkVehicle.goto (MAVSDK)':<40}{med:>10.2f}{p95:>10.2f}{1.0:>8.2f}")
    print(
        f"{'bare pymavlink COMMAND_INT -> ACK':<40}{raw_med:>10.2f}{raw_p95:>10.2f}"
        f"{raw_med / med:>8.2f}"
    )
    print(
        f"{'in-process sim backend goto (wall)':<40}{loc_med:>10.2f}{loc_p95:>10.2f}"
        f"{loc_med / med:>8.2f}"
    )
    print(
        f"MAVSDK goto / bare MAVLink: {med / raw_med:.1f}x; "
        f"MAVSDK goto / in-process: {med / loc_med:.1f}x "
        f"(stdev MAVSDK {statistics.pstdev(mav['goto']) * 1000:.2f} ms)"
    )


if __name__ == "__main__":
    main()
