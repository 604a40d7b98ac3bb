"""Shared set-up for the executor's tests: a small field, a test policy package, a sim run."""

from __future__ import annotations

import asyncio
import math
import sys
from pathlib import Path

import numpy as np
from mavsdk.exceptions import MavsdkError

from aqr_field.flight.journal import TELEMETRY, last_battery
from aqr_field.mission import load_mission
from aqr_field.perception.frames import scout_frame_source
from aqr_field.policy.capture_net import CaptureNet
from aqr_field.policy.package import build_package, load_package
from aqr_field.policy.qtable import ScoutQTable

# a 50 m x 40 m block near the demo's field (lon span 0.00048 deg = 50 m at -20.54 lat)
SMALL_MISSION = """
name: small
field:
  bounds: {{lat_min: -20.54000, lon_min: -47.40100, lat_max: -20.53964, lon_max: -47.40052}}
  ground_alt_amsl_m: 1000
grid: {{cols: 5, rows: 5}}
capture_grid: {{cols: 3, rows: 3}}
altitudes: {{scout_m: 12, capture_m: 4, orbit_passes_m: [0.5, 2.0]}}
speeds: {{cruise_m_s: 5.0, capture_m_s: 2.0, climb_m_s: 2.0}}
scout: {{route: {route}, steps: {scout_steps}, detector: {detector}, camera: {camera},
        flight: {flight}}}
capture: {{policy: {policy}, steps: {capture_steps}, top_k: 1}}
orbit: {{radius_m: 1.2, azimuths: 6}}
geofence: {{margin_m: 15, max_alt_m: 30}}
battery: {{reserve_frac: 0.25, capacity_min: {capacity_min}}}
safety: {{min_clearance_m: 0.3, link_loss_timeout_s: 10, command_retries: 2}}
vehicles:
{vehicles}
policy: policy.aqrpkg
output: runs/small
sim:
  seed: {seed}
  wind: {{mean_m_s: {wind}, direction_deg: 270, gust_sigma_m_s: 1.0, gust_tau_s: 5.0}}
  gps: {{sigma_m: 1.0, bias_sigma_m: 1.5, bias_tau_s: 30.0}}
"""

# aqr-fly in a child process (for SIGKILL / SIGINT tests), the venv's own interpreter
AQR_FLY = [sys.executable, "-c", "import sys; from aqr_field.cli import main; sys.exit(main())"]

PAIR = (
    "  - {name: scout, role: scout, backend: sim}\n  - {name: capture, role: capture, backend: sim}"
)
SINGLE = "  - {name: solo, role: both, backend: sim}"


def always_capture_net() -> dict[str, np.ndarray]:
    """Weights of a capture DQN that always picks CAPTURE (bias only)."""
    rng = np.random.default_rng(1)
    arrays = {
        "fc1.weight": rng.normal(0, 0.1, (64, 10)),
        "fc1.bias": np.zeros(64),
        "fc2.weight": rng.normal(0, 0.1, (32, 64)),
        "fc2.bias": np.zeros(32),
        "fc3.weight": np.zeros((5, 32)),
        "fc3.bias": np.array([0, 0, 0, 0, 5.0]),
    }
    return {k: v.astype(np.float32) for k, v in arrays.items()}


def write_small_mission(
    folder: Path,
    *,
    vehicles: str = PAIR,
    route: str = "lawnmower",
    scout_steps: int = 30,
    capture_steps: int = 4,
    seed: int = 3,
    wind: float = 3.0,
    capacity_min: float = 20.0,
    detector: str = "oracle",
    camera: str = "{width: 160, height: 90, period_s: 1.0}",
    detector_model: bytes | None = None,
    policy: str = "dqn",
    flight: str = "trajectory",
) -> Path:
    """A small mission and its test policy package (top-1 cell: the centre) in ``folder``.

    The scout senses with the simulator's oracle unless ``detector="model"``; then
    ``detector_model`` (ONNX bytes) goes into the package.
    """
    folder.mkdir(parents=True, exist_ok=True)
    values = np.zeros((25, 5))
    values[2 * 5 + 2] = 1.0  # cell (2, 2) is the table's best: the capture region
    ScoutQTable(values, cols=5, rows=5).save(folder / "q.json")
    (folder / "c.npz").write_bytes(CaptureNet.from_arrays(always_capture_net()).to_npz_bytes())
    pkg = folder / "policy.aqrpkg"
    if not pkg.exists():
        model = None
        if detector_model is not None:
            model = folder / "detector.onnx"
            model.write_bytes(detector_model)
        build_package(
            folder / "q.json", folder / "c.npz", pkg, deployment_epsilon=0.0, detector_path=model
        )
    path = folder / "mission.yaml"
    path.write_text(
        SMALL_MISSION.format(
            vehicles=vehicles,
            route=route,
            scout_steps=scout_steps,
            capture_steps=capture_steps,
            seed=seed,
            wind=wind,
            capacity_min=capacity_min,
            detector=detector,
            camera=camera,
            policy=policy,
            flight=flight,
        )
    )
    return path


def plant_disease_under_region(fleet, mission, radius_m: float = 2.5) -> list[int]:
    """Make the plants near the capture region's centre diseased; returns their indices."""
    grid = mission.grid_map()
    e, n = (float(v) for v in grid.cell_center_enu(2, 2))
    plants = fleet.world.plants
    d = np.hypot(np.asarray(plants.x_m) - e, np.asarray(plants.y_m) - n)
    near = np.flatnonzero(d < radius_m)
    plants.stage[near] = 5  # diseased
    return [int(i) for i in near]


def fly(
    mission_path: Path,
    run_dir: Path,
    *,
    setup=None,
    images: bool = False,
    route: str | None = None,
    resume: bool = False,
    handover_wait_s: float = 60.0,
    **executor_kw,
):
    """Fly a mission in the in-process sim; returns (summary, fleet, executor)."""
    from aqr_field.flight.executor import MissionExecutor
    from aqr_field.vehicles.factory import build_fleet

    mission = load_mission(mission_path)
    package = load_package(mission.policy_path)
    # resumed, the simulated drones keep the charge they had when the run stopped (as rehearse)
    charge = last_battery(run_dir / TELEMETRY) if resume else None
    fleet = build_fleet(mission, "sim", images=images, image_scale=0.25, battery_frac=charge)
    if setup is not None:
        setup(fleet, mission)
    if mission.scout.detector == "model" and "scout_frames" not in executor_kw:
        scout = mission.vehicle_for("scout").name
        executor_kw["scout_frames"] = scout_frame_source(
            mission, world=fleet.world, drone_name=scout
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    executor = MissionExecutor(
        mission,
        package,
        fleet.vehicles,
        run_dir,
        plants=fleet.plants,
        camera=fleet.camera,
        route=route,
        resume=resume,
        handover_wait_s=handover_wait_s,
        **executor_kw,
    )

    async def main():
        try:
            return await executor.run()
        finally:
            await fleet.close()

    return asyncio.run(main()), fleet, executor


def inside_fence_and_landed(fleet, mission) -> dict[str, bool]:
    fence = mission.geofence_area()
    out = {}
    for name, drone in fleet.world.vehicles.items():
        e, n, u = drone.true_enu()
        out[name] = bool(
            drone.on_ground and not drone.armed and u == 0.0 and fence.contains_enu(e, n)
        )
    return out


def horizontal(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def orbits_flown(events: list[dict], plants) -> list[tuple[dict, list[dict]]]:
    """Each orbit's start event and its frames, checked: around a positive plant, once
    per plant, one frame per planned waypoint (at most the paper's 12)."""
    starts = [e for e in events if e["ev"] == "orbit_start"]
    assert starts, "no orbit was flown"
    assert len({s["plant"] for s in starts}) == len(starts)  # once per plant
    flown = []
    for start in starts:
        p = start["plant"]
        assert plants.positive[p]
        frames = [e for e in events if e["ev"] == "frame" and e.get("plant") == p]
        assert 1 <= len(frames) == start["waypoints"] <= 12
        flown.append((start, frames))
    return flown


async def arm_once_fixed(action) -> None:
    """Arm through MAVSDK's ``ActionAsync``, retried until the sim receiver has its first
    3-D fix (the sim refuses arming without one, as PX4 does)."""
    for _ in range(40):
        try:
            await action.arm()
            return
        except MavsdkError:
            await asyncio.sleep(0.25)
    await action.arm()  # the last try's refusal is the test's error
