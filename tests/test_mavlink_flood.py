"""``aqr-fly sim serve`` under a COMMAND_LONG flood: heartbeats and physics keep their rate.

The MAVLink sim serves one drone. For 10 s its socket always has another COMMAND_LONG
waiting: a flood faster than any handler, as 20,000 in 10 s were on a loaded host
(over loopback the rate a handler keeps up with depends on the machine, so the link is
saturated by a double of the socket: ``SaturatedLink``, real underneath). The
heartbeats the autopilot sends and the simulated seconds its physics steps are counted
in a quiet window and in the flood's window of the same wall length: the flood's must
be at least 0.8x the quiet one's (a baseline in the same run, so a loaded host slows
both; no wall-clock tolerance).
"""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink2

from sim_backend.mavlink_autopilot import MavlinkSimServer, free_udp_port
from sim_backend.world import World

WINDOW_S = 10.0


class SaturatedLink:
    """An endpoint's UDP socket with a datagram always waiting while ``flood()`` runs."""

    def __init__(self, sock: socket.socket, datagram: bytes):
        self.sock, self.datagram = sock, datagram
        self.until = 0.0
        self.served = 0

    def flood(self, seconds: float) -> None:
        self.until = time.monotonic() + seconds
        time.sleep(seconds)

    def recvfrom(self, size: int):
        if time.monotonic() < self.until:
            self.served += 1
            return self.datagram, ("127.0.0.1", 14550)
        return self.sock.recvfrom(size)

    def __getattr__(self, name):  # fileno (select), sendto, close: the real socket's
        return getattr(self.sock, name)


def _command_long() -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = mav.command_long_encode(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                  mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    return msg.pack(mav)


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
    server = MavlinkSimServer(world, speed=1.0)
    endpoint = server.add_vehicle(world.add_vehicle("a"), sysid=1, port=port)
    link = endpoint.sock = SaturatedLink(endpoint.sock, _command_long())
    with server:
        quiet = _window(endpoint, world, lambda: time.sleep(WINDOW_S))
        flooded = _window(endpoint, world, lambda: link.flood(WINDOW_S))
        assert server.error is None
    gcs.close()
    assert quiet[0] >= 5 and quiet[1] >= 5.0, quiet  # the baseline: the sim was running
    assert flooded[0] >= 0.8 * quiet[0], (flooded, quiet)
    assert flooded[1] >= 0.8 * quiet[1], (flooded, quiet)
    # the flood was read and answered, not ignored
    assert link.served > 1000 and endpoint.sent_counts.get("COMMAND_ACK", 0) >= link.served - 1
