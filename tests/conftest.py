"""The suite's tiers: ``pytest -m "not slow"`` is the fast one (minutes), ``pytest`` all of it.

Slow are the modules that fly whole missions (in-process sim, MAVLink sim, MAVSDK), train
(policies, the detector, sweeps on Ray) or render many frames: each of their tests costs
seconds to minutes. A module is listed here rather than marked in its file, so the tiers
are read in one place; a test of a fast module that turns slow can be marked itself
(``@pytest.mark.slow``).
"""

from __future__ import annotations

import pytest

SLOW_MODULES = {
    "test_bad_input_corpus",
    "test_battery_count",
    "test_capture",
    "test_capture_planner",
    "test_capture_seen",
    "test_confirm_vehicles",
    "test_dataset_attach",
    "test_detector_train",
    "test_executor",
    "test_export",
    "test_faults",
    "test_field_history",
    "test_fixed_camera",
    "test_fly_cli",
    "test_ground_height",
    "test_handover_wait",
    "test_link_loss",
    "test_mavlink_autopilot",
    "test_mavlink_hardening",
    "test_mavlink_mission",
    "test_mavsdk_backend",
    "test_mavsdk_log",
    "test_mavsdk_mission",
    "test_mission_split",
    "test_no_way_out",
    "test_param_retries",
    "test_planner_resume",
    "test_report",
    "test_resume_segments",
    "test_scout_camera",
    "test_scout_frames",
    "test_scout_mission",
    "test_sweep",
    "test_sweep_address",
    "test_train_cli",
    "test_unusual_fields",
    "test_vehicle_ownership",
}

# single slow tests of otherwise fast modules (module::test name, without parameters)
SLOW_TESTS = {
    "test_orbit_legs::test_the_demo_capture_drones_true_track_keeps_clear_of_every_canopy",
    "test_capture_net::test_matches_the_trainers_qnetwork_after_learning",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module is not None else ""
        name = getattr(item, "originalname", item.name)
        if module in SLOW_MODULES or f"{module}::{name}" in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
