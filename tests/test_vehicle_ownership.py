"""Who owns a vehicle: one aqr-fly per connection, and no run takes over a flying vehicle."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys

import pytest
from exec_support import SINGLE, fly
from exec_support import write_small_mission as small
from test_mavsdk_backend import first, flying, ready_vehicle, sim

from aqr_field.errors import VehicleError
from aqr_field.flight.journal import read_journal
from aqr_field.vehicles.connection_lock import connection_key, lock_connection
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ("udpin://0.0.0.0:14797", "udpin://127.0.0.1:14797"),  # one port under address reuse
        ("serial:///dev/ttyACM0:57600", "serial:///dev/ttyACM0:921600"),
        ("tcpout://10.0.0.2:5760", "tcpout://10.0.0.2:5760"),
    ],
)
def test_urls_that_reach_one_vehicle_share_a_lock(a, b):
    assert connection_key(a) == connection_key(b)
    held = lock_connection(a, "first")
    with pytest.raises(VehicleError, match=rf"already in use by pid {os.getpid()} \(user "):
        lock_connection(b, "second")
    held.release()
    lock_connection(b, "second").release()  # free again once released


def test_different_ports_do_not_conflict():
    assert connection_key("udpin://0.0.0.0:14790") != connection_key("udpin://0.0.0.0:14791")
    a = lock_connection("udpin://0.0.0.0:14790", "a")
    lock_connection("udpin://0.0.0.0:14791", "b").release()
    a.release()


def test_a_second_client_on_a_connected_url_is_refused_before_it_binds():
    async def scenario(urls):
        v = await ready_vehicle("one", urls[0])
        try:
            with pytest.raises(VehicleError, match="already in use"):
                await MavsdkVehicle("two", urls[0]).connect(timeout_s=5)
        finally:
            await v.close()
        # closed: the URL is free for the next run
        again = await ready_vehicle("three", urls[0])
        await again.close()

    with sim() as (_server, urls):
        asyncio.run(scenario(urls))


def test_the_first_state_of_a_flying_vehicle_says_it_flies():
    """No default 'disarmed, on the ground' state before the autopilot has reported it."""

    async def scenario(urls):
        pilot = await ready_vehicle("pilot", urls[0])
        await flying(pilot, 6.0)
        await pilot.close()
        late = MavsdkVehicle("late", urls[0])
        # listening from before the connection: the very first state published counts
        first_state = asyncio.create_task(first(late.state_stream(), lambda s: True, 15))
        await asyncio.sleep(0)
        try:
            await late.connect(timeout_s=10)
            s = await first_state
            assert (s.armed, s.in_air) == (True, True) and s.flight_mode != "UNKNOWN"
        finally:
            await late.close()

    with sim() as (_server, urls):
        asyncio.run(scenario(urls))


def test_a_run_refuses_a_vehicle_that_is_already_flying(tmp_path):
    path = small(tmp_path, vehicles=SINGLE, scout_steps=5, capture_steps=2)

    def airborne(fleet, mission):
        drone = fleet.world.vehicles["solo"]
        drone.arm()
        drone.takeoff(8.0)
        for _ in range(100):
            fleet.world.step(0.1)

    with pytest.raises(VehicleError, match="solo: the vehicle is already flying"):
        fly(path, tmp_path / "run", setup=airborne)
    events = [e["ev"] for e in read_journal(tmp_path / "run" / "journal.jsonl")]
    assert "armed" not in events and "preflight_ok" not in events


def test_the_lock_is_machine_wide_whatever_the_temp_folder(tmp_path):
    """A second aqr-fly with another TMPDIR (or another user) meets the same lock."""
    url = "udpin://0.0.0.0:14793"
    held = lock_connection(url, "first")
    try:
        code = (
            "from aqr_field.vehicles.connection_lock import lock_connection\n"
            f"lock_connection({url!r}, 'second')"
        )
        env = {**os.environ, "TMPDIR": str(tmp_path)}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=False)
        assert out.returncode != 0
        assert f"already in use by pid {os.getpid()}" in out.stderr
    finally:
        held.release()
