"""The time model's PX4 profile: chosen for missions flown through MAVSDK, PX4 SITL's fitted
costs on top of the sim's form (take-off, a cell passed, a frame), the rest unchanged."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from aqr_field.mission import load_mission
from aqr_field.planning import energy
from aqr_field.planning.energy import FlightModel, Px4FlightModel

MISSIONS = Path(__file__).resolve().parents[1] / "missions"


def _px4_mission(tmp_path: Path, **scout) -> Path:
    doc = yaml.safe_load((MISSIONS / "px4_sitl.yaml").read_text())
    doc["scout"].update(scout)
    doc["policy"] = str(MISSIONS / doc["policy"])
    path = tmp_path / "px4.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_a_mavsdk_mission_gets_px4_costs_and_a_sim_mission_the_sims(tmp_path):
    px4 = FlightModel.for_mission(load_mission(_px4_mission(tmp_path)))
    sim = FlightModel.for_mission(load_mission(MISSIONS / "demo.yaml"))
    assert type(px4) is Px4FlightModel and type(sim) is FlightModel
    assert px4.pass_s == energy.PX4_PASS_S
    base = FlightModel(capacity_s=px4.capacity_s, climb_m_s=px4.climb_m_s,
                       cruise_m_s=px4.cruise_m_s, wind_m_s=px4.wind_m_s, gust_m_s=px4.gust_m_s)
    # a cell passed: the leg at cruise plus PX4's pass cost instead of the sim's
    extra = px4.leg(10.0, 5.0, stop=False).time_s - base.leg(10.0, 5.0, stop=False).time_s
    assert extra == pytest.approx(energy.PX4_PASS_S - energy.PASS_S)
    assert px4.leg(10.0, 5.0, stop=False).time_s == pytest.approx(2.0 + energy.PX4_PASS_S)
    assert px4.frame().time_s == pytest.approx(energy.PX4_FRAME_S)
    assert px4.takeoff(15.0).time_s == pytest.approx(15.0 / px4.climb_m_s + energy.PX4_TAKEOFF_S)
    # stopped legs, climbs and the return keep the sim's costs
    assert px4.leg(10.0, 2.0).time_s == pytest.approx(base.leg(10.0, 2.0).time_s)
    assert px4.return_home(50.0, 4.0, 15.0) == base.return_home(50.0, 4.0, 15.0)
    # the battery follows the time at the same rates
    assert px4.frame().frac == pytest.approx(energy.PX4_FRAME_S * px4.rate())


def test_a_route_flown_as_repositions_is_charged_px4s_reposition_pass_cost(tmp_path):
    model = FlightModel.for_mission(load_mission(_px4_mission(tmp_path, flight="reposition")))
    assert type(model) is Px4FlightModel
    assert model.pass_s == energy.PX4_REPOSITION_PASS_S > energy.PX4_PASS_S
