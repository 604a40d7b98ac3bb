"""``aqr-fly check``'s flight estimate against the flown flight, per vehicle, in the simulator.

For the demo, the rotated field and missions the energy model was not tuned on (another
field size and shape, a smaller battery, a stronger wind, two capture drones; each
derived from the demo's file here), prints check's estimated flight time and battery
beside what the in-process simulator flew (flight = armed to landed; battery from the
simulator's), with the error in per cent. No images; the scout's camera and detector as
each mission says. Every figure is deterministic (the simulator is seeded), so
``check_readme_figures.py --estimates`` diffs the table against the README.

    nice python benchmarks/bench_check_estimate.py [--workers 2] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import tempfile
from pathlib import Path

import yaml
from bench_capture_yield import fly_one

from aqr_field.cli.check import summarise
from aqr_field.flight.journal import read_journal
from aqr_field.mission import load_mission
from aqr_field.readiness import check_ready

ROOT = Path(__file__).resolve().parents[1]
TWO_CAPTURE = [{"name": "scout", "role": "scout", "backend": "sim"},
               {"name": "capture", "role": "capture", "backend": "sim"},
               {"name": "capture2", "role": "capture", "backend": "sim"}]
# name: (base file, overrides): the last three were not used to set energy.py
MISSIONS = {
    "demo": ("demo.yaml", {}),
    "rotated_field": ("rotated_field.yaml", {}),
    "small_field": ("demo.yaml", {
        "field": {"corner": {"lat": -20.5400, "lon": -47.4010}, "heading_deg": 10,
                  "width_m": 63, "length_m": 48, "ground_alt_amsl_m": 1000},
        "scout": {"steps": 120}, "battery": {"capacity_min": 15}, "sim": {"seed": 11}}),
    "windy_small_battery": ("demo.yaml", {
        "battery": {"capacity_min": 16},
        "sim": {"seed": 21, "wind": {"mean_m_s": 6.0, "direction_deg": 120,
                                     "gust_sigma_m_s": 1.5}}}),
    "two_capture": ("demo.yaml", {"vehicles": TWO_CAPTURE, "sim": {"seed": 31}}),
}


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        if k == "field" or not isinstance(v, dict) or not isinstance(base.get(k), dict):
            out[k] = v
        else:
            out[k] = _merge(base[k], v)
    return out


def mission_file(name: str, out: Path) -> Path:
    base_file, over = MISSIONS[name]
    m = _merge(yaml.safe_load((ROOT / "missions" / base_file).read_text()), over)
    m["name"] = name.replace("_", "-")
    m["policy"] = str(ROOT / "policies" / "demo.aqrpkg")
    m["output"] = str(out)
    path = out / f"{name}.yaml"
    path.write_text(yaml.safe_dump(m, sort_keys=False))
    return path


def _flown(run_dir: Path, summary: dict) -> dict[str, tuple[float, float]]:
    """Per vehicle: (seconds from armed to landed, battery used) as flown."""
    events = read_journal(run_dir / "journal.jsonl")
    out = {}
    for name, v in summary["vehicles"].items():
        armed = next((e["time_s"] for e in events
                      if e["ev"] == "armed" and e.get("vehicle") == name), None)
        landed = next((e["time_s"] for e in events
                       if e["ev"] == "landed" and e.get("vehicle") == name), None)
        if armed is not None and landed is not None:
            out[name] = (landed - armed, v["battery_used_frac"] or 0.0)
    return out


def _one(job: tuple) -> tuple[str, list[dict]]:
    name, out = job
    path = mission_file(name, out)
    mission = load_mission(path)
    estimate = summarise(mission, check_ready(mission))["estimate"]
    run_dir = out / name
    flown = _flown(run_dir, fly_one(path, run_dir))
    rows = []
    for v in estimate["vehicles"]:
        if v["name"] in flown:
            t, b = flown[v["name"]]
            rows.append({"vehicle": v["name"], "time_est": v["time_s"], "time_flown": t,
                         "battery_est": v["battery_frac"], "battery_flown": b})
    return name, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="keep the missions and run folders here")
    ap.add_argument("--json", action="store_true", help="the rows as JSON, no table")
    args = ap.parse_args()
    results = fly_all(Path(args.out or tempfile.mkdtemp(prefix="bench-check-")), args.workers)
    if args.json:
        print(json.dumps(results, indent=1))
        return
    lines, worst = table_lines(results)
    print("\n".join(lines))
    print(f"\nworst error {worst:.1%} (goal: within 15 %)")


def fly_all(out: Path, workers: int = 2) -> dict[str, list[dict]]:
    """Every mission's rows (check's estimate and the flown flight per vehicle)."""
    out.mkdir(parents=True, exist_ok=True)
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return dict(pool.map(_one, [(name, out) for name in MISSIONS]))


def table_lines(results: dict[str, list[dict]]) -> tuple[list[str], float]:
    """The README's markdown table and the worst relative error in it."""
    lines = ["| mission | vehicle | time est / flown | battery est / flown |", "|---|---|---|---|"]
    worst = 0.0
    for name in MISSIONS:
        for r in results[name]:
            dt = r["time_est"] / r["time_flown"] - 1.0
            db = r["battery_est"] / r["battery_flown"] - 1.0 if r["battery_flown"] else 0.0
            worst = max(worst, abs(dt), abs(db))
            lines.append(f"| {name} | {r['vehicle']} | {r['time_est']:.0f} s / "
                         f"{r['time_flown']:.0f} s ({dt:+.1%}) | {r['battery_est']:.1%} / "
                         f"{r['battery_flown']:.1%} ({db:+.1%}) |")
    return lines, worst


if __name__ == "__main__":
    main()
