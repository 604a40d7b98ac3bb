"""Flight planning over the plant map: orbital inspections (and capture tours)."""

from aqr_field.planning.orbit import (
    DroppedWaypoint,
    OrbitPlan,
    OrbitWaypoint,
    fixed_mount_passes,
    plan_orbit,
)

__all__ = ["DroppedWaypoint", "OrbitPlan", "OrbitWaypoint", "fixed_mount_passes", "plan_orbit"]
