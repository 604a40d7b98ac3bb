"""The scout's perception: which detector a mission flies, and frames turned into the detection map.

``load_scout_detector`` is called before anything connects or arms (``check`` and
``fly``): a ``scout.detector: model`` mission needs a package with a detector that
loads. ``FrameMapper`` runs the detector on one frame, georeferences each box centre
from the pose at exposure and merges the ground points into the ``DetectionMap``.

A box touching the image edge is the box of the plant's visible part, its centre not
the plant's: it is left out (frames overlap, so the plant is seen whole in another).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aqr_field.errors import ConfigError
from aqr_field.field.camera import Camera
from aqr_field.mission import Mission
from aqr_field.perception.detection_map import DetectionMap, MappedPlant
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.georef import georeference
from aqr_field.policy.package import PolicyPackage
from aqr_field.vehicles.base import CameraPoseStamp

__all__ = ["BOX_CENTRE_UP_M", "FrameMapper", "load_scout_detector", "scout_camera"]

# A box centre is where the camera sees the middle of the plant's body, not its stem: the
# ray through it is cut at half the class's typical height (healthy bushes about 1.8 m,
# diseased 1.5 m, dead 1.1 m); the plane z = 0 would put an off-nadir plant metres out
# (its top is 1.8 m nearer the lens), and one height for all would still be 0.2 m off.
BOX_CENTRE_UP_M = (0.9, 0.75, 0.55)  # per project class: healthy, diseased, dead
ALTITUDE_SIGMA_M = 0.3  # barometer-aided relative altitude
EDGE_PX = 2.0  # a box this close to the image edge is cut by it


def scout_camera(mission: Mission) -> Camera:
    """The scout camera's intrinsics from ``scout.camera`` (size and horizontal FoV)."""
    c = mission.scout.camera
    return Camera(c.width, c.height, c.hfov_deg)


def load_scout_detector(mission: Mission, package: PolicyPackage) -> OnnxDetector | None:
    """The detector a mission's scout flies, loaded; None for ``oracle``.

    Raises ``ConfigError`` when a ``model`` mission's package holds no detector and
    ``DetectorError`` (from the detector) when the model does not load: both one line,
    before any vehicle is touched.
    """
    s = mission.scout
    if s.detector == "oracle":
        return None
    if package.detector is None:
        where = f"{mission.source}: " if mission.source is not None else ""
        raise ConfigError(
            f"{where}scout.detector: model, but the package {package.source} holds no detector "
            "(aqr-fly package ... --detector MODEL.onnx; or scout.detector: oracle, the "
            "simulator's sensor)"
        )
    return OnnxDetector(package.detector, conf=s.confidence, iou=s.iou)


@dataclass
class FrameMapper:
    """One frame at a time: detect, georeference the box centres, merge into the map."""

    detector: OnnxDetector
    camera: Camera
    detections: DetectionMap
    altitude_sigma_m: float = ALTITUDE_SIGMA_M
    plane_up_m: tuple[float, float, float] = BOX_CENTRE_UP_M
    frames: int = 0
    boxes: int = 0
    _reported: set[int] = field(default_factory=set)

    def detect(self, image: np.ndarray):
        """The detector's boxes on one BGR frame (pure: safe to run in a worker thread)."""
        return self.detector.detect(image)

    def merge(self, dets, pose: CameraPoseStamp, time_s: float) -> list[MappedPlant]:
        """Merge one frame's boxes; returns the plants that became positive with it."""
        self.frames += 1
        w, h = self.camera.width_px, self.camera.height_px
        xyxy = dets.xyxy
        inside = (
            (xyxy[:, 0] > EDGE_PX)
            & (xyxy[:, 1] > EDGE_PX)
            & (xyxy[:, 2] < w - EDGE_PX)
            & (xyxy[:, 3] < h - EDGE_PX)
        )
        dets = dets[inside]
        if len(dets) == 0:
            return []
        self.boxes += len(dets)
        # sigma within the frame only: the pose's GPS error is common to all its boxes, and
        # the map registers the frame against what it already holds (detection_map.py)
        points = georeference(
            self.camera,
            pose,
            dets.centres,
            position_sigma_m=0.0,
            altitude_sigma_m=self.altitude_sigma_m,
            plane_up_m=np.asarray(self.plane_up_m)[dets.class_id],
        )
        ok = points.valid
        if not ok.any():
            return []
        plants = self.detections.add_frame(
            points.east[ok], points.north[ok], dets.class_id[ok], dets.confidence[ok],
            points.sigma_m[ok], time_s,
        )
        news = []
        for plant in plants:
            if plant.positive and plant.id not in self._reported:
                self._reported.add(plant.id)
                news.append(plant)
        return news
