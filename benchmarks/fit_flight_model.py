"""Fit ``planning.energy``'s constants to what the built-in simulator flies, by least squares.

Flies a set of missions (the demo's field at other seeds, winds, gusts and batteries; the
oracle scout, no images, the capture planner) in the in-process simulator and records
every simulation step (each drone's true velocity, the wind, its battery) and every leg
the flight commands (``FlightAgent.fly_to``: when it started and ended, its length,
climb, speed, stopped or passed through). Then fits, each by linear least squares
(``numpy.linalg.lstsq``):

- battery, per 1-s window aloft: ``rate * capacity_s - 1 = K_AIR (v_air / 10)^2 +
  K_CLIMB max(v_up, 0) / 2``; armed on the ground: ``GROUND_RATE``;
- wind: the model knows only the ground speed and the mission's wind, so the air speed's
  mean square is ``v^2 + WIND_GAIN * w^2 + GUST_GAIN * gust^2`` (``w`` the mean wind,
  ``gust`` its sigma), fitted over the same windows;
- legs: the time of a leg beyond its motion at the commanded speed (``STOP_S`` for a
  leg that stops, ``PASS_S`` for one flown through), a frame's time between arriving at
  its stop and leaving it (``FRAME_S``), the take-off beyond its climb (``TAKEOFF_S``),
  the landing beyond its descent at the landing speed (``LAND_S``).

It prints each fitted constant beside the value in ``energy.py`` and the residuals
(RMS, and the total over every piece: the model's time against the flown time).

    nice python benchmarks/fit_flight_model.py [--missions 6] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import tempfile
from pathlib import Path

import numpy as np
import yaml
from bench_capture_yield import fly_one

from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.flight.journal import read_journal
from aqr_field.planning import energy

ROOT = Path(__file__).resolve().parents[1]
# (seed, mean wind m/s, gust sigma m/s, battery minutes): spread so the wind terms separate
# (the first ones alone already spread the wind and the gusts)
MISSIONS = [
    (300, 0.0, 0.5, 12), (302, 6.0, 1.0, 12), (303, 3.0, 2.0, 12), (306, 4.0, 2.5, 15),
    (301, 3.0, 1.0, 12), (304, 5.0, 0.5, 15), (305, 1.0, 1.5, 15), (307, 2.0, 0.0, 15),
]
SCOUT_STEPS = 60


def _mission(base: dict, seed: int, wind: float, gust: float, minutes: float, out: Path) -> Path:
    m = json.loads(json.dumps(base))
    m["name"] = f"fit-{seed}"
    m["sim"]["seed"] = seed
    m["sim"]["wind"].update(mean_m_s=wind, gust_sigma_m_s=gust)
    m["battery"]["capacity_min"] = minutes
    m["scout"].update(steps=SCOUT_STEPS, detector="oracle")
    m["capture"]["policy"] = "planner"
    m["policy"] = str(ROOT / "policies" / "demo.aqrpkg")
    m["output"] = str(out)
    path = out / f"{m['name']}.yaml"
    path.write_text(yaml.safe_dump(m))
    return path


def _record_legs(legs: list[dict]) -> None:
    """Every ``fly_to`` of this process, with its start, end and geometry."""
    flown = FlightAgent.fly_to

    async def fly_to(self, e, n, alt_rel_m, yaw_deg=float("nan"), tol_m=1.5, speed_m_s=None,
                     stop=True, aim_beyond_m=0.0):
        t0 = self.clock.now()
        # a leg's length as a plan counts it: from the last leg's target (the drone is let
        # go within the tolerance of it, already on its way), else from where it is
        last = next((g for g in reversed(legs) if g["vehicle"] == self.name), None)
        pe, pn, pz = last["to"] if last else (*self.position, self.alt_rel_m)
        ok = await flown(self, e, n, alt_rel_m, yaw_deg, tol_m, speed_m_s, stop, aim_beyond_m)
        legs.append({"vehicle": self.name, "t0": t0, "t1": self.clock.now(),
                     "dxy": math.hypot(e - pe, n - pn), "dz": alt_rel_m - pz,
                     "to": (e, n, alt_rel_m),
                     "speed": speed_m_s or self.mission.speeds.cruise_m_s, "stop": stop})
        return ok

    FlightAgent.fly_to = fly_to


def _fly(job: tuple) -> dict:
    """One mission: its steps (per vehicle, 1-s windows), legs and journal events."""
    path, run_dir = job
    legs: list[dict] = []
    _record_legs(legs)
    steps: list[tuple] = []

    def setup(fleet):
        world = fleet.world
        step = world.step

        def stepped(dt_s=None):
            t = step(dt_s)
            w = world.wind.velocity()
            for name, d in world.vehicles.items():
                steps.append((name, t, d.armed, d.on_ground, *d.vel, *w, d.battery.used_frac,
                              *d.pos, *d.home))
            return t

        world.step = stepped

    fly_one(path, run_dir, setup=setup)
    mission = yaml.safe_load(path.read_text())
    return {"mission": mission, "steps": steps, "legs": legs,
            "events": read_journal(run_dir / "journal.jsonl")}


def _windows(flight: dict, window_s: float = 1.0):
    """Per vehicle and window: airborne?, mean (air/10)^2, climb/2, ground^2, drain * cap."""
    m = flight["mission"]
    cap = m["battery"]["capacity_min"] * 60.0
    wind, gust = m["sim"]["wind"]["mean_m_s"], m["sim"]["wind"]["gust_sigma_m_s"]
    rows = []
    by_vehicle: dict[str, list] = {}
    for s in flight["steps"]:
        by_vehicle.setdefault(s[0], []).append(s[1:])
    for steps in by_vehicle.values():
        a = np.array(steps, dtype=float)[:, :9]  # t, armed, on_ground, ve, vn, vu, we, wn, used
        k = np.floor(a[:, 0] / window_s).astype(int)
        for w in np.unique(k):
            s = a[k == w]
            if len(s) < 3 or not s[:, 1].all() or len(set(s[:, 2])) != 1:
                continue  # a window that arms, disarms, takes off or lands
            drain = (s[-1, 8] - s[0, 8]) / (s[-1, 0] - s[0, 0]) * cap
            air2 = ((s[:, 3] - s[:, 6]) ** 2 + (s[:, 4] - s[:, 7]) ** 2).mean()
            rows.append((bool(s[0, 2] == 0), air2 / 100.0, np.maximum(s[:, 5], 0).mean() / 2.0,
                         (s[:, 3] ** 2 + s[:, 4] ** 2).mean(), wind**2, gust**2, drain))
    return rows


def _lstsq(a: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    coef, *_ = np.linalg.lstsq(np.atleast_2d(a.T).T, y, rcond=None)
    rms = float(np.sqrt(np.mean((np.atleast_2d(a.T).T @ coef - y) ** 2))) if len(y) else math.nan
    return coef, rms


def _motion_s(leg: dict, climb: float) -> float:
    """The leg's motion at the commanded speeds, as ``FlightModel.move`` counts it."""
    t_z = leg["dz"] / climb if leg["dz"] > 0 else -leg["dz"] / energy.DESCEND_M_S
    return max(leg["dxy"] / leg["speed"], t_z)


def _pieces(flight: dict):
    """(stop legs, pass legs, frame dwells, take-offs, landings): observed minus motion."""
    m, ev = flight["mission"], flight["events"]
    climb = m["speeds"]["climb_m_s"]
    frames = [e for e in ev if e["ev"] == "frame"]
    stop, pas, frame, takeoff, land = [], [], [], [], []
    for v in {leg["vehicle"] for leg in flight["legs"]}:
        legs = sorted((g for g in flight["legs"] if g["vehicle"] == v), key=lambda g: g["t0"])
        for g in legs:
            (stop if g["stop"] else pas).append(g["t1"] - g["t0"] - _motion_s(g, climb))
        times = [f["time_s"] for f in frames if f["vehicle"] == v]
        for a, b in zip(legs, legs[1:], strict=False):
            n = sum(a["t1"] - 1e-6 <= t <= b["t0"] + 1e-6 for t in times)
            if n == 1:
                frame.append(b["t0"] - a["t1"])
    for v in {e.get("vehicle") for e in ev if e["ev"] == "armed"}:
        mine = [e for e in ev if e.get("vehicle") == v]
        armed = next(e["time_s"] for e in mine if e["ev"] == "armed")
        done = next((e for e in mine if e["ev"] == "takeoff_done"), None)
        if done is not None:
            takeoff.append(done["time_s"] - armed - done["alt_rel_m"] / climb)
        ret = next((e["time_s"] for e in mine if e["ev"] == "phase" and e["phase"] == "return"),
                   None)
        landed = next((e["time_s"] for e in mine if e["ev"] == "landed"), None)
        if ret is not None and landed is not None:
            land.append((v, ret, landed))
    return stop, pas, frame, takeoff, land


def _landing_residuals(flight: dict, land: list, stop_s: float) -> list[float]:
    """A return's time beyond the RTL climb, the leg home and the descent (and their stops)."""
    m = flight["mission"]
    rtl, climb = m["altitudes"]["scout_m"], m["speeds"]["climb_m_s"]
    cruise = m["speeds"]["cruise_m_s"]
    out = []
    for v, t_ret, t_landed in land:
        track = [s for s in flight["steps"] if s[0] == v]
        at = min(track, key=lambda s: abs(s[1] - t_ret))
        x, y, z, hx, hy, hz = at[10:16]
        up = max(rtl - (z - hz), 0.0)
        motion = up / climb + math.hypot(x - hx, y - hy) / cruise + rtl / energy.LAND_M_S
        stops = (1 if up > 0 else 0) + 1
        out.append(t_landed - t_ret - motion - stops * stop_s)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", type=int, default=len(MISSIONS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    base = yaml.safe_load((ROOT / "missions" / "demo.yaml").read_text())
    out = Path(args.out or tempfile.mkdtemp(prefix="fit-flight-"))
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(_mission(base, *spec, out), out / f"run-{spec[0]}")
            for spec in MISSIONS[: args.missions]]
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        flights = pool.map(_fly, jobs)
    print(f"{len(flights)} missions flown ({out})")

    rows = np.array([r for f in flights for r in _windows(f)], dtype=float)
    air, ground = rows[rows[:, 0] == 1], rows[rows[:, 0] == 0]
    (k_air, k_climb), rms_b = _lstsq(air[:, 1:3], air[:, 6] - 1.0)
    ground_rate, rms_g = _lstsq(np.ones((len(ground), 1)), ground[:, 6])
    (wind_gain, gust_gain), rms_w = _lstsq(air[:, 4:6], air[:, 1] * 100.0 - air[:, 3])
    stop, pas, frame, takeoff, land = ([] for _ in range(5))
    for f in flights:
        for acc, got in zip((stop, pas, frame, takeoff, land), _pieces(f), strict=True):
            acc += got
    fits = {}
    for name, obs in (("STOP_S", stop), ("PASS_S", pas), ("FRAME_S", frame),
                      ("TAKEOFF_S", takeoff)):
        c, rms = _lstsq(np.ones((len(obs), 1)), np.asarray(obs, float))
        fits[name] = (float(c[0]), rms, len(obs))
    landing = [r for f in flights for r in _landing_residuals(
        f, _pieces(f)[4], fits["STOP_S"][0])]
    c, rms = _lstsq(np.ones((len(landing), 1)), np.asarray(landing, float))
    fits["LAND_S"] = (float(c[0]), rms, len(landing))
    fits["K_AIR"] = (float(k_air), rms_b, len(air))
    fits["K_CLIMB"] = (float(k_climb), rms_b, len(air))
    fits["GROUND_RATE"] = (float(ground_rate[0]), rms_g, len(ground))
    fits["WIND_GAIN"] = (float(wind_gain), rms_w, len(air))
    fits["GUST_GAIN"] = (float(gust_gain), rms_w, len(air))
    print(f"{'constant':12s} {'fitted':>8s} {'energy.py':>10s} {'samples':>8s} "
          f"{'residual RMS':>13s}")
    for name, (value, rms, n) in fits.items():
        now = getattr(energy, name, float("nan"))
        print(f"{name:12s} {value:8.3f} {now:10.3f} {n:8d} {rms:13.3f}")
    print("residual units: s for the times; hover drains per s for the battery and ground "
          "rows; m^2/s^2 for the wind (one window's air speed against the mean: heading-bound)")


if __name__ == "__main__":
    main()
