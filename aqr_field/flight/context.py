"""What every flight phase shares in one run, typed, so a reader sees what a phase may touch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aqr_field.dataset.writer import DatasetWriter
from aqr_field.field.camera import Box, Camera, project_plants
from aqr_field.flight.coordinator import Coordinator
from aqr_field.flight.flight_agent import FlightAgent
from aqr_field.flight.journal import Journal, ResumeState
from aqr_field.flight.plant_ids import PlantIds
from aqr_field.mission import Mission
from aqr_field.perception.detection_map import DetectionMap
from aqr_field.perception.frames import FrameSource
from aqr_field.planning.coverage import FramingRecord
from aqr_field.planning.orbit import PlantMap
from aqr_field.policy.package import PolicyPackage
from aqr_field.vehicles.base import CameraPoseStamp, CapturedFrame

__all__ = ["RunContext"]


@dataclass
class RunContext:
    """What every phase shares: the mission, the policy, the records and what is done."""

    mission: Mission
    package: PolicyPackage
    journal: Journal
    writer: DatasetWriter
    coordinator: Coordinator
    resume: ResumeState
    route: str | None = None
    plants: PlantMap | None = None
    camera: Camera | None = None
    frames: dict[str, dict] = field(default_factory=dict)
    orbited: set[int] = field(default_factory=set)
    frames_dropped: int = 0  # frames the disk could not hold (journalled ``frame_dropped``)
    # the plant-level map both scout detectors fill (the model's georeferenced boxes, or
    # the oracle's true positions), so the capture side reads one source
    detections: DetectionMap = field(default_factory=DetectionMap)
    # added to the vehicle clock for the map's frame times: a resumed run's clock starts
    # again at 0, its frames go on after the replayed ones (``executor._restore_map``)
    map_time_offset: float = 0.0
    # the run's ids of its map's plants (what the journal and frame ids name), the same
    # across --resume; the map's own ids for a fresh run
    plant_ids: PlantIds = field(default_factory=PlantIds)
    detector: Any = None  # the loaded OnnxDetector of a scout.detector: model mission
    scout_frames: FrameSource | None = None
    perception: dict = field(default_factory=dict)  # the scout camera's counts, for the summary
    # the capture frames' poses and what they show, shared by every capture drone (planner)
    framing: FramingRecord | None = None

    def subset(self, idx: np.ndarray) -> PlantMap | None:
        return self.plants.subset(idx) if hasattr(self.plants, "subset") else self.plants

    def project(self, agent: FlightAgent, frame: CapturedFrame) -> list[Box]:
        """Labels for a real frame: the plant map seen from the *filtered* pose (projected)."""
        if self.plants is None or self.camera is None:
            return []
        e, n = agent.position
        up = frame.alt_rel_m - agent.ground_rel_m  # above the ground, not above home
        pose = CameraPoseStamp(e, n, up, frame.pose.yaw_deg, frame.pose.pitch_deg)
        return project_plants(self.camera, pose, self.plants)
