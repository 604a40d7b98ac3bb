"""``aqr-fly sim serve`` under a COMMAND_LONG flood: heartbeats and physics keep their rate.

The MAVLink sim serves one drone; a thread sends 20,000 COMMAND_LONG in 10 s from
loopback at its port. The heartbeats the autopilot sends and the simulated seconds its
physics steps are counted in a quiet window and in the flood's window of the same wall
length: the flood's must be at least 0.8x the quiet one's (a baseline in the same run,
so a loaded host slows both).
"""

from __future__ import annotations

import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink2

from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World

FLOOD = 20_000
WINDOW_S = 10.0


class _Sender:
    """pymavlink's file interface over a UDP socket aimed at the autopilot."""

    def __init__(self, sock: socket.socket, to: tuple[str, int]):
        self.sock, self.to = sock, to

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.to)


def _flood(to: tuple[str, int]) -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink2.MAVLink(_Sender(sock, to), srcSystem=255, srcComponent=190)
    start = time.monotonic()
    for k in range(FLOOD):
        mav.command_long_send(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                              mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        ahead = start + (k + 1) * WINDOW_S / FLOOD - time.monotonic()
        if ahead > 0:  # paced: 2,000 a second
            time.sleep(ahead)
    sock.close()


def _window(endpoint, world, run) -> tuple[int, float]:
    """Heartbeats sent and simulated seconds stepped while ``run`` runs."""
    beats, sim = endpoint.sent_counts.get("HEARTBEAT", 0), world.clock.now()
    run()
    return endpoint.sent_counts.get("HEARTBEAT", 0) - beats, world.clock.now() - sim


def test_a_command_flood_leaves_heartbeats_and_physics_at_their_rate():
    world = World(-20.54, -47.401, 1000.0)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # where the autopilot sends
    port = free_udp_port()
    gcs.bind(("127.0.0.1", port))
    with MavlinkSimServer(world, speed=1.0) as server:
        endpoint = server.add_vehicle(world.add_vehicle("a"), sysid=1, port=port)
        autopilot = endpoint.sock.getsockname()
        quiet = _window(endpoint, world, lambda: time.sleep(WINDOW_S))
        flooder = threading.Thread(target=_flood, args=(autopilot,))
        flooded = _window(endpoint, world, lambda: (flooder.start(), flooder.join()))
        assert server.error is None
    gcs.close()
    assert quiet[0] >= 5 and quiet[1] >= 5.0, quiet  # the baseline: the sim was running
    assert flooded[0] >= 0.8 * quiet[0], (flooded, quiet)
    assert flooded[1] >= 0.8 * quiet[1], (flooded, quiet)
    assert endpoint.sent_counts.get("COMMAND_ACK", 0) > 0  # the flood was read, not ignored
