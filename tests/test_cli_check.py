"""``aqr-fly check``: the shipped missions pass, and every malformed mission file gets exit 2
with one line per problem naming the field path, and no traceback."""

from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from aqr_field.cli import main
from aqr_field.flight.capture_tour import PLAN_MARGIN_FRAC
from aqr_field.planning import energy

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
DEMO = yaml.safe_load((MISSIONS / "demo.yaml").read_text())
# edited copies are written elsewhere: they fly the shipped package, named absolutely
DEMO["policy"] = str(MISSIONS.parent / "policies" / "demo.aqrpkg")
DEMO["scout"]["detector"] = "oracle"  # the shipped package holds no detector model yet


def _edit(fn: Callable[[dict], None]) -> Callable[[], str]:
    def make() -> str:
        data = copy.deepcopy(DEMO)
        fn(data)
        return yaml.safe_dump(data, sort_keys=False)
    return make


def _set(path: str, value) -> Callable[[], str]:
    """Set a dotted path (``vehicles.1.backend``) of the demo to ``value``."""
    def fn(data: dict) -> None:
        *parents, last = path.split(".")
        node = data
        for key in parents:
            node = node[int(key)] if key.isdigit() else node[key]
        node[int(last) if last.isdigit() else last] = value
    return _edit(fn)


def _drop(path: str) -> Callable[[], str]:
    def fn(data: dict) -> None:
        *parents, last = path.split(".")
        node = data
        for key in parents:
            node = node[key]
        del node[last]
    return _edit(fn)


def _rename(section: str, old: str, new: str) -> Callable[[], str]:
    def fn(data: dict) -> None:
        node = data[section] if section else data
        node[new] = node.pop(old)
    return _edit(fn)


def _corner_field(**extra) -> Callable[[], str]:
    def fn(data: dict) -> None:
        data["field"] = {"corner": {"lat": -20.54, "lon": -47.401}, "width_m": 105,
                         "length_m": 75, **extra}
    return _edit(fn)


DEMO_TEXT = (MISSIONS / "demo.yaml").read_text()
SIM_PX4 = {"name": "capture", "role": "capture", "backend": "mavsdk"}

# (id, file text maker, expected substrings, one per expected problem line)
BAD_MISSIONS: list[tuple[str, Callable[[], str], list[str]]] = [
    ("wrong-type-altitude", _set("altitudes.scout_m", "high"),
     ["altitudes.scout_m: input should be a valid number (got 'high')"]),
    ("string-number", _set("speeds.cruise_m_s", "5"), ["speeds.cruise_m_s: input should be"]),
    ("bool-for-number", _set("speeds.climb_m_s", True), ["speeds.climb_m_s:"]),
    ("float-for-int", _set("grid.cols", 2.5), ["grid.cols: input should be a valid integer"]),
    ("missing-field", _drop("field"), ["field: required but missing"]),
    ("empty-section", _set("field", None),
     ["field: expected a section of key: value settings, got null"]),
    ("list-for-section", _set("speeds", [5, 2, 2]),
     ["speeds: expected a section of key: value settings, got a list"]),
    ("missing-vehicles-and-output", _edit(lambda d: (d.pop("vehicles"), d.pop("output"))),
     ["vehicles: required but missing", "output: required but missing"]),
    ("inverted-lat", _edit(lambda d: d["field"]["bounds"].update(lat_min=-20.5393,
                                                                 lat_max=-20.5400)),
     ["field.bounds.lat_max: must be greater than lat_min"]),
    ("inverted-lon", _edit(lambda d: d["field"]["bounds"].update(lon_min=-47.4000,
                                                                 lon_max=-47.4010)),
     ["field.bounds.lon_max: must be greater than lon_min"]),
    ("nan-bound", _set("field.bounds.lat_min", float("nan")),
     ["field.bounds.lat_min: input should be a finite number (got nan)"]),
    ("lat-out-of-range", _set("field.bounds.lat_max", 95.0),
     ["field.bounds.lat_max: input should be less than or equal to 90"]),
    ("huge-field", _set("field.bounds.lon_max", -46.0), ["field: ", "larger than 20 km"]),
    ("negative-altitude", _set("altitudes.capture_m", -4),
     ["altitudes.capture_m: input should be greater than 0 (got -4)"]),
    ("capture-above-scout", _set("altitudes.capture_m", 20),
     ["altitudes.capture_m: must be below scout_m"]),
    ("scout-above-fence", _set("altitudes.scout_m", 50),
     ["altitudes.scout_m: 50 m is above the geofence ceiling"]),
    ("wind-beyond-the-airframe", _edit(lambda d: d["sim"]["wind"].update(mean_m_s=20)),
     ["sim.wind.mean_m_s: 20 m/s mean + 2 x 1 m/s gusts = 22.0 m/s is at or above the "
      "vehicle's maximum airspeed (19.6 m/s)"]),
    ("scout-above-the-legal-ceiling", _edit(lambda d: (d["altitudes"].update(scout_m=9000),
                                                       d["geofence"].update(max_alt_m=10000))),
     ["altitudes.scout_m: 9000 m is above the ceiling safety.ceiling_agl_m (120 m above "
      "ground)"]),
    ("scout-above-a-lower-ceiling", _edit(lambda d: d.setdefault("safety", {}).update(
        ceiling_agl_m=10)),
     ["altitudes.scout_m: 15 m is above the ceiling safety.ceiling_agl_m (10 m above ground)"]),
    ("empty-orbit-passes", _set("altitudes.orbit_passes_m", []),
     ["altitudes.orbit_passes_m: list should have at least 1 item"]),
    ("unknown-backend", _set("vehicles.1.backend", "px4"),
     ["vehicles[1].backend: input should be 'sim' or 'mavsdk' (got 'px4')"]),
    ("unknown-role", _set("vehicles.0.role", "spotter"), ["vehicles[0].role: input should be"]),
    ("mavsdk-without-connection", _set("vehicles.1", dict(SIM_PX4)),
     ["vehicles[1].connection: required for backend mavsdk"]),
    ("old-udp-url", _set("vehicles.1", dict(SIM_PX4, connection="udp://:14540")),
     ["vehicles[1].connection: not a MAVSDK connection URL: 'udp://:14540'"]),
    ("udpin-without-ip", _set("vehicles.1", dict(SIM_PX4, connection="udpin://:14540")),
     ["vehicles[1].connection: udpin listens on a local IPv4 address"]),
    ("bad-port", _set("vehicles.1", dict(SIM_PX4, connection="udpin://0.0.0.0:99999")),
     ["vehicles[1].connection: port 99999 is out of range"]),
    ("serial-without-baud", _set("vehicles.1", dict(SIM_PX4, connection="serial:///dev/ttyACM0")),
     ["vehicles[1].connection: not a MAVSDK connection URL"]),
    ("connection-on-sim", _set("vehicles.0.connection", "udpin://0.0.0.0:14540"),
     ["vehicles[0].connection: only used with backend mavsdk"]),
    ("duplicate-vehicle-names", _set("vehicles.1.name", "scout"),
     ["vehicles[1].name: 'scout' is already the name of vehicles[0]"]),
    ("no-capture-vehicle", _edit(lambda d: d["vehicles"].pop()),
     ["vehicles: no vehicle flies the capture role"]),
    ("two-scouts", _set("vehicles.1.role", "scout"),
     ["vehicles[1].role: vehicles[0] already flies the scout role"]),
    ("no-vehicles", _set("vehicles", []), ["vehicles: list should have at least 1 item"]),
    ("unknown-top-key", _rename("", "altitudes", "altitude"),
     ["altitude: unknown key; did you mean 'altitudes'?"]),
    ("unknown-nested-key", _rename("speeds", "cruise_m_s", "cruise"),
     ["speeds.cruise: unknown key; did you mean 'cruise_m_s'?"]),
    ("corner-without-heading", _corner_field(),
     ["field.heading_deg: required when the field is given by its corner"]),
    ("bounds-and-corner", _edit(lambda d: d["field"].update(corner={"lat": -20.54,
                                                                    "lon": -47.401})),
     ["field.corner: give either bounds or corner"]),
    ("zero-columns", _set("grid.cols", 0), ["grid.cols: input should be greater than or equal"]),
    ("reserve-over-one", _set("battery.reserve_frac", 1.5), ["battery.reserve_frac:"]),
    ("top-k-over-cells", _set("capture.top_k", 500), ["capture.top_k: 500 is more than"]),
    ("two-vertex-fence", _set("geofence", {"max_alt_m": 40, "polygon": [[-20.5, -47.4],
                                                                          [-20.6, -47.4]]}),
     ["geofence.polygon: list should have at least 3 items"]),
    ("fence-margin-and-polygon", _set("geofence.polygon", [[-20.6, -47.5], [-20.6, -47.3],
                                                           [-20.4, -47.3], [-20.4, -47.5]]),
     ["geofence.polygon: give either margin_m or polygon, not both"]),
    ("fence-vertex-out-of-range",
     _set("geofence", {"max_alt_m": 40, "polygon": [[-20.5, -47.4], [-200.6, -47.3],
                                                    [-20.6, -47.3]]}),
     ["geofence.polygon[1]: [lat, lon] out of range"]),
    ("negative-wind", _set("sim.wind.mean_m_s", -1.0), ["sim.wind.mean_m_s:"]),
    ("bad-name", _set("name", "my mission!"), ["name: string should match pattern"]),
    ("several-problems", _edit(lambda d: (d["altitudes"].update(scout_m=-1),
                                          d["vehicles"][0].update(backend="ardupilot"),
                                          d["speeds"].update(cruse_m_s=3))),
     ["altitudes.scout_m:", "speeds.cruse_m_s: unknown key", "vehicles[0].backend:"]),
    ("yaml-syntax-error", lambda: DEMO_TEXT.replace("grid: {cols: 10, rows: 10}",
                                                    "grid: {cols: 10, rows: 10"),
     ["YAML syntax error: line"]),
    ("yaml-tab-indent", lambda: "name: x\nfield:\n\tbounds: {}\n", ["YAML syntax error: line 3"]),
    ("duplicate-yaml-key", lambda: DEMO_TEXT + "altitudes: {scout_m: 30}\n",
     ["YAML syntax error: line", "duplicate key 'altitudes' (first on line"]),
    ("empty-file", lambda: "", ["the file is empty"]),
    ("comments-only", lambda: "# nothing here\n", ["the file is empty"]),
    ("not-a-mapping", lambda: "- name: demo\n- field: {}\n",
     ["a mission is a YAML mapping of sections", "got a list"]),
    ("scalar-document", lambda: "just a string\n", ["got a string"]),
    ("python-object-tag", lambda: "name: !!python/object/apply:os.system ['true']\n",
     ["YAML syntax error"]),
]


def _check_lines(err: str, path: Path, expected: list[str]) -> None:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    # one line per problem, each naming the file
    assert all(line.startswith(f"error: {path}: ") for line in lines), lines
    if len(expected) > 1 and any(e.endswith(":") or "unknown key" in e for e in expected):
        assert len(lines) == len(expected), lines
    text = "\n".join(lines)
    for want in expected:
        assert want in text, f"{want!r} not in {text!r}"


@pytest.mark.parametrize("name,make,expected", BAD_MISSIONS, ids=[b[0] for b in BAD_MISSIONS])
def test_bad_mission_exits_2_with_one_line_per_problem(tmp_path, capsys, name, make, expected):
    path = tmp_path / f"{name}.yaml"
    path.write_text(make())
    rc = main(["check", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2
    assert out == ""
    _check_lines(err, path, expected)


def test_there_are_at_least_twenty_malformed_cases():
    assert len(BAD_MISSIONS) >= 20


def test_bad_mission_with_json_prints_the_problems_as_json_too(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_text(_set("vehicles.1.backend", "px4")())
    assert main(["check", str(path), "--json"]) == 2
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert doc["valid"] is False and len(doc["problems"]) == 1
    assert "vehicles[1].backend" in doc["problems"][0]
    assert err.strip() == f"error: {doc['problems'][0]}"


def test_unreadable_inputs(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    assert main(["check", str(missing)]) == 2
    assert capsys.readouterr().err.strip() == f"error: {missing}: no such mission file"
    assert main(["check", str(tmp_path)]) == 2
    assert "is a folder, not a mission file" in capsys.readouterr().err
    huge = tmp_path / "huge.yaml"
    huge.write_text(DEMO_TEXT + "#" * (2 << 20) + "\n")
    assert main(["check", str(huge)]) == 2
    assert "over the 1048576-byte limit" in capsys.readouterr().err
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    assert main(["check", str(binary)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {binary}: cannot read the mission file")
    assert "Traceback" not in err


def _aqr_fly() -> str:
    found = shutil.which("aqr-fly") or str(Path(sys.executable).with_name("aqr-fly"))
    assert Path(found).exists(), "aqr-fly console script not installed"
    return found


@pytest.mark.parametrize("case", ["unknown-backend", "yaml-syntax-error"])
def test_bad_mission_through_the_installed_command(tmp_path, case):
    name, make, expected = next(b for b in BAD_MISSIONS if b[0] == case)
    path = tmp_path / f"{name}.yaml"
    path.write_text(make())
    proc = subprocess.run([_aqr_fly(), "check", str(path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    _check_lines(proc.stderr, path, expected)


# ---------------------------------------------------------------- valid missions
@pytest.mark.parametrize("name", ["demo", "rotated_field", "px4_sitl"])
def test_shipped_missions_check_ok(capsys, name):
    assert main(["check", str(MISSIONS / f"{name}.yaml")]) == 0
    out = capsys.readouterr().out
    assert "estimated flight" in out and "an estimate" in out
    assert "scout grid" in out and "geofence" in out


def test_a_policy_trained_for_another_field_is_flagged(capsys):
    # the shipped package was trained for the demo field (its manifest says so)
    assert main(["check", str(MISSIONS / "demo.yaml")]) == 0
    assert "trained for" not in capsys.readouterr().err
    assert main(["check", str(MISSIONS / "rotated_field.yaml")]) == 0
    err = capsys.readouterr().err
    assert "demo.aqrpkg was trained for the field of mission 'demo', not this one" in err


def test_json_summary_has_the_numbers(capsys):
    from aqr_field.mission import load_mission

    assert main(["check", str(MISSIONS / "rotated_field.yaml"), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["valid"] is True and s["mission"] == "rotated-field"
    assert s["field"]["width_m"] == 105.0 and s["field"]["length_m"] == 75.0
    assert s["field"]["area_ha"] == pytest.approx(0.7875)
    assert s["grid"]["cell_width_m"] == 10.5 and s["grid"]["cell_length_m"] == 7.5
    assert s["geofence"]["area_ha"] == pytest.approx((135 * 105) / 10_000, abs=1e-3)
    est = s["estimate"]
    assert est["is_estimate"] is True and est["assumptions"]
    mission = load_mission(MISSIONS / "rotated_field.yaml")
    # the scout alone: at least climbing and descending, and covering the route at cruise
    scout = next(v for v in est["vehicles"] if v["role"] == "scout")
    floor_s = 2 * 15 / 2.0 + s["scout_route"]["distance_m"] / 5.0
    assert scout["time_s"] >= floor_s
    # the drain is at least the hover drain (capacity = hover endurance), more in the wind
    assert scout["time_s"] / 60 / 20 <= scout["battery_frac"] <= 1.3 * scout["time_s"] / 60 / 20
    assert len(est["vehicles"]) == len(mission.vehicles)


def test_both_role_vehicle_carries_both_flights(capsys):
    assert main(["check", str(MISSIONS / "px4_sitl.yaml"), "--json"]) == 0
    est = json.loads(capsys.readouterr().out)["estimate"]
    (px4,) = est["vehicles"]
    # it flies on from the route's end to the capture: the scout's own return is not flown
    scout = est["scout"]
    assert scout["return_s"] > 15 / 0.7  # at least the landing from the scout altitude
    assert px4["time_s"] == pytest.approx(
        scout["time_s"] - scout["return_s"] + est["capture"]["time_s"], abs=0.3)
    # a PX4: each planner visit budgeted as PX4 SITL flew them (the shipped mission's
    # camera is fixed: one orbit pass), its simulated battery drained linearly in armed time
    assert est["capture"]["orbit_s"] == pytest.approx(energy.PX4_FIXED_VISIT_S, abs=0.05)
    assert px4["battery_frac"] == pytest.approx(
        px4["time_s"] * energy.PX4_DRAIN / (20 * 60.0), abs=0.002)
    # as many visits as fit what the scout flight leaves (its return is not flown): one
    # more would eat into the 30 % reserve and the planner's margin; PX4 SITL flew 10
    # shorter ones here (issue 22: check 64 %, flown 68 % of the battery)
    # (the return home from the last visit kept in the budget too)
    visit_frac = est["capture"]["orbit_s"] * energy.PX4_DRAIN / (20 * 60.0)
    return_frac = scout["return_s"] * energy.PX4_DRAIN / (20 * 60.0)
    assert est["capture"]["orbits"] == 7
    assert px4["battery_frac"] <= 1 - 0.30 < (px4["battery_frac"] + visit_frac
                                              + PLAN_MARGIN_FRAC + return_frac)


def test_a_flight_that_cannot_keep_its_reserve_fails_the_check(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_text(_set("battery.capacity_min", 4)())
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "battery: scout needs about" in err and "25% reserve" in err
    assert "battery.capacity_min >= " in err and "fewer scout.steps" in err
    assert "Traceback" not in err


def test_broken_policy_package_fails_the_check(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    path.write_text(_set("policy", "broken.aqrpkg")())
    (tmp_path / "broken.aqrpkg").write_bytes(b"PK\x03\x04 not really a zip")
    assert main(["check", str(path)]) == 2
    out, err = capsys.readouterr()
    assert err.startswith("error: ") and "broken.aqrpkg" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_more_orbits_cost_more_time(capsys):
    times = []
    for n in ("0", "10"):
        assert main(["check", str(MISSIONS / "demo.yaml"), "--json", "--orbits", n]) == 0
        est = json.loads(capsys.readouterr().out)["estimate"]
        times.append(est["capture"]["time_s"])
        orbit_s = est["capture"]["orbit_s"]
    assert times[1] - times[0] == pytest.approx(10 * orbit_s, abs=0.5)


def test_a_wind_near_the_airframes_limit_is_a_warning(tmp_path, capsys):
    path = tmp_path / "m.yaml"
    def windy(d: dict) -> None:
        d["sim"]["wind"].update(mean_m_s=15)
        d["battery"]["capacity_min"] = 60  # so the battery estimate keeps its reserve
    path.write_text(_edit(windy)())
    assert main(["check", str(path)]) == 0
    err = capsys.readouterr().err
    assert "warning: sim.wind: 15 m/s mean + 2 x 1 m/s gusts = 17.0 m/s is near the " in err
