"""The mission's GPS receiver (``gps:``): real flights model it, the simulator flies it,
and a mission expecting RTK on a vehicle with a 3-D fix is warned before arming."""

from __future__ import annotations

import pytest
import yaml
from exec_support import SINGLE, fly, inside_fence_and_landed, write_small_mission

from aqr_field.errors import MissionError
from aqr_field.flight.journal import read_journal
from aqr_field.mission import GPS_RECEIVERS, load_mission
from aqr_field.vehicles.factory import build_fleet


def _with(path, **sections):
    doc = yaml.safe_load(path.read_text())
    for key, value in sections.items():
        if value is None:
            doc.pop(key, None)
        else:
            doc[key] = value
    path.write_text(yaml.safe_dump(doc))
    return path


def test_receiver_kinds_have_their_documented_defaults(tmp_path):
    path = write_small_mission(tmp_path)
    assert load_mission(path).gps.kind == "standard"
    for kind, (sigma, bias, tau) in GPS_RECEIVERS.items():
        g = load_mission(_with(path, gps={"kind": kind})).gps
        assert (g.sigma_m, g.bias_sigma_m, g.bias_tau_s) == (sigma, bias, tau)
    g = load_mission(_with(path, gps={"kind": "rtk", "bias_sigma_m": 0.05})).gps
    assert (g.sigma_m, g.bias_sigma_m, g.fix_type) == (0.02, 0.05, 6)


def test_an_unknown_receiver_is_one_line(tmp_path):
    path = _with(write_small_mission(tmp_path), gps={"kind": "ppk"})
    with pytest.raises(MissionError, match="gps.kind") as err:
        load_mission(path)
    assert "\n" not in str(err.value).strip()


def test_the_simulator_flies_the_missions_rtk(tmp_path):
    path = _with(write_small_mission(tmp_path), gps={"kind": "rtk"})
    doc = yaml.safe_load(path.read_text())
    doc["sim"].pop("gps")  # sim: says nothing about the receiver
    path.write_text(yaml.safe_dump(doc))
    mission = load_mission(path)
    assert mission.simulated_gps().bias_sigma_m == 0.02 and mission.simulated_fix_type() == 6
    fleet = build_fleet(mission, "sim", images=False)
    drone = fleet.world.vehicles["scout"]
    fix = drone.gps.sample(1.0, drone.true_enu())
    assert fix.fix_type == 6
    assert abs(fix.east_m - drone.true_enu()[0]) < 0.2


def test_rtk_expected_on_a_3d_fix_warns_once_before_arming(tmp_path, capsys):
    path = write_small_mission(tmp_path, vehicles=SINGLE, scout_steps=4, capture_steps=1)
    doc = yaml.safe_load(path.read_text())
    doc["gps"] = {"kind": "rtk"}
    doc["sim"]["gps"]["fix"] = "3d"  # the simulated receiver has no corrections
    path.write_text(yaml.safe_dump(doc))
    summary, fleet, executor = fly(path, tmp_path / "run")
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "expects RTK" in ln]
    assert warnings == ["warning: gps: the mission expects RTK (kind rtk) but solo fix type 3 "
                        "(RTK float is 5, fixed 6): the map will be only as good as that fix"]
    events = [e["ev"] for e in read_journal(tmp_path / "run" / "journal.jsonl")]
    assert events.index("gps_fix_warning") < events.index("preflight_ok")
    assert events.count("gps_fix_warning") == 1
    assert all(inside_fence_and_landed(fleet, executor.mission).values())


class _NotTheirs:
    """``sim.gps`` of a real vehicle's mission: reading it is the defect."""

    def __getattr__(self, name):
        raise AssertionError(f"a real flight read sim's {name}")


def test_a_real_vehicle_flight_never_reads_sim_gps(tmp_path):
    """The flight code (agents, their position filters, the scout's map, the executor)
    given a mission whose ``sim.gps`` fails when read, flown as a real
    fleet is (no simulated world handed to the executor): it flies, and the filter and
    the map model the mission's ``gps:``."""
    path = _with(write_small_mission(tmp_path, scout_steps=6, capture_steps=1),
                 gps={"kind": "sbas"})
    mission = load_mission(path)
    fleet = build_fleet(mission, "sim", images=False)  # the world may read sim: it is sim
    poisoned = mission.model_copy(update={"sim": mission.sim.model_copy(
        update={"gps": _NotTheirs()})})
    poisoned._source = mission.source

    import asyncio

    from aqr_field.flight.executor import MissionExecutor
    from aqr_field.policy.package import load_package

    (tmp_path / "run").mkdir()
    executor = MissionExecutor(poisoned, load_package(mission.policy_path), fleet.vehicles,
                               tmp_path / "run", plants=None, camera=fleet.camera)

    async def main():
        try:
            return await executor.run()
        finally:
            await fleet.close()

    asyncio.run(main())
    filters = {a.name: a.filter.bias_sigma_m for a in executor.agents.values()}
    assert filters == {"scout": 0.6, "capture": 0.6}  # sbas, not sim's 1.5
    assert executor.ctx.detections.bias_sigma_m == 0.6
    assert all(inside_fence_and_landed(fleet, mission).values())
