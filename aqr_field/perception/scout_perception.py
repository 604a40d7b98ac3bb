"""The scout's perception: which detector a mission flies, and frames turned into the detection map.

``load_scout_detector`` is called before anything connects or arms (``check`` and
``fly``): a ``scout.detector: model`` mission needs a package with a detector that
loads. ``FrameMapper`` runs the detector on one frame, georeferences each box centre
from the pose at exposure and merges the ground points into the ``DetectionMap``.

A box touching the image edge is the box of the plant's visible part, its centre not
the plant's: its centre is put back from the extent it shows (``cut_box_centres``), and
the map lets it join a mapped plant but start one only when a second view confirms it
(``DetectionMap.add_frame``'s ``cut``): about 3 % of the positives are seen only cut.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aqr_field.errors import ConfigError
from aqr_field.field.camera import Camera
from aqr_field.mission import Mission
from aqr_field.perception.detection_map import DetectionMap, MappedPlant
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.detector_probe import probe_detector
from aqr_field.perception.gcp import find_markers
from aqr_field.perception.georef import georeference
from aqr_field.policy.package import DETECTOR, PolicyPackage
from aqr_field.vehicles.base import CameraPoseStamp

__all__ = ["BOX_CENTRE_UP_M", "FrameMapper", "load_scout_detector", "replay_frame",
           "scout_camera"]

# A box centre is where the camera sees the middle of the plant's body, not its stem: the
# ray through it is cut at half the class's typical height (healthy bushes about 1.8 m,
# diseased 1.5 m, dead 1.1 m); the plane z = 0 would put an off-nadir plant metres out
# (its top is 1.8 m nearer the lens), and one height for all would still be 0.2 m off.
BOX_CENTRE_UP_M = (0.9, 0.75, 0.55)  # per project class: healthy, diseased, dead
ALTITUDE_SIGMA_M = 0.3  # barometer-aided relative altitude
EDGE_PX = 2.0  # a box this close to the image edge is cut by it
# A box cut by one edge still shows the plant's far side and its full extent along the
# edge: a canopy is about as wide as long from above, so its centre is half that extent in
# from the far side (replayed on recorded frames, true pose: 0.21 m median, 0.45 m p90 from
# the plant at half or more visible; the visible part's centre: 0.49 / 0.88 m).
CUT_VISIBLE_FRAC = 0.5  # less of the plant in the frame than this: not mapped from it
CUT_SIGMA_M = 0.3


def _edges(xyxy: np.ndarray, width: int, height: int) -> tuple[np.ndarray, ...]:
    """Which edge each box touches: left, top, right, bottom."""
    return (xyxy[:, 0] <= EDGE_PX, xyxy[:, 1] <= EDGE_PX, xyxy[:, 2] >= width - EDGE_PX,
            xyxy[:, 3] >= height - EDGE_PX)


def cut_visible(xyxy: np.ndarray, width: int, height: int) -> np.ndarray:
    """The share of the plant a box shows: its cut extent over its whole one (1 whole, 0 for
    a box cut on both axes or across the frame, which has no whole extent to go by)."""
    left, top, right, bottom = _edges(xyxy, width, height)
    w, h = xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]
    across = (left | right) & ~(top | bottom)  # cut in x, whole in y
    along = (top | bottom) & ~(left | right)
    share = np.ones(len(xyxy))
    share = np.where(across, np.minimum(w / np.maximum(h, 1e-6), 1.0), share)
    share = np.where(along, np.minimum(h / np.maximum(w, 1e-6), 1.0), share)
    both = ((left & right) | (top & bottom) | ((left | right) & (top | bottom)))
    return np.where(both, 0.0, share)


def cut_box_centres(xyxy: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixel centres of the plants behind the boxes, and which boxes are cut: a box
    cut by one edge has its centre half its whole extent in from its far side."""
    left, top, right, bottom = _edges(xyxy, width, height)
    size = np.maximum(xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1])
    c = (xyxy[:, :2] + xyxy[:, 2:]) / 2.0
    cx = np.where(left & ~right, xyxy[:, 2] - size / 2, np.where(right & ~left,
                                                                  xyxy[:, 0] + size / 2, c[:, 0]))
    cy = np.where(top & ~bottom, xyxy[:, 3] - size / 2, np.where(bottom & ~top,
                                                                  xyxy[:, 1] + size / 2, c[:, 1]))
    return np.column_stack([cx, cy]), left | top | right | bottom


def scout_camera(mission: Mission) -> Camera:
    """The scout camera's intrinsics from ``scout.camera`` (size and horizontal FoV)."""
    c = mission.scout.camera
    return Camera(c.width, c.height, c.hfov_deg)


def load_scout_detector(mission: Mission, package: PolicyPackage) -> OnnxDetector | None:
    """The detector a mission's scout flies, loaded; None for ``oracle``.

    Raises ``ConfigError`` when a ``model`` mission's package holds no detector and
    ``DetectorError`` (from the detector) when the model does not load or gives an
    unusable output on a rendered frame (``probe_detector``): both one line, before any
    vehicle is touched.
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
    detector = OnnxDetector(package.detector, conf=s.confidence, iou=s.iou,
                            source=f"policy {package.source}: {DETECTOR}")
    probe_detector(detector)
    return detector


def replay_frame(detections: DetectionMap, frame: dict) -> list[MappedPlant | None]:
    """One frame's ground points (``FrameMapper.last_frame``, or as journalled) merged
    into ``detections``: replayed in order, a journal's frames rebuild the map exactly."""
    return detections.add_frame(
        np.asarray(frame["east"], float), np.asarray(frame["north"], float),
        np.asarray(frame["class_id"], int), np.asarray(frame["confidence"], float),
        np.asarray(frame["sigma_m"], float), float(frame["time_s"]),
        cut=np.asarray(frame["cut"], bool),
    )


@dataclass
class FrameMapper:
    """One frame at a time: detect, georeference the box centres, merge into the map."""

    detector: OnnxDetector
    camera: Camera
    detections: DetectionMap
    altitude_sigma_m: float = ALTITUDE_SIGMA_M
    plane_up_m: tuple[float, float, float] = BOX_CENTRE_UP_M
    cut_visible_frac: float = CUT_VISIBLE_FRAC  # above 1: cut boxes left out
    frames: int = 0
    boxes: int = 0
    markers_seen: int = 0  # ground control marker sightings merged
    # map ids already reported as new positives (a resumed run's: those it journalled)
    reported: set[int] = field(default_factory=set)
    # the last merged frame's ground points as ``DetectionMap.add_frame`` took them (None:
    # nothing merged): journalled, a resumed run replays them into the same map
    last_frame: dict | None = None

    def detect(self, image: np.ndarray):
        """The detector's boxes on one BGR frame (pure: safe to run in a worker thread)."""
        return self.detector.detect(image)

    def look(self, image: np.ndarray) -> tuple:
        """The detector's boxes and, where the map has ground control points, the markers
        in view (``gcp.find_markers``: ids, centre pixels); pure, as ``detect``."""
        gcps = self.detections.gcps
        return self.detect(image), (find_markers(image, set(gcps)) if gcps else None)

    def merge(self, dets, pose: CameraPoseStamp, time_s: float,
              markers: tuple | None = None) -> list[MappedPlant]:
        """Merge one frame's boxes (and its ground control markers, ``look``'s); returns
        the plants that became positive with it."""
        news = self._merge_boxes(dets, pose, time_s)
        if markers is not None and len(markers[0]):
            self.markers_seen += self._merge_markers(markers, pose, time_s)
        return news

    def _merge_markers(self, markers: tuple, pose: CameraPoseStamp, time_s: float) -> int:
        """The markers' centres georeferenced onto their surveyed heights, handed to the map
        for the frame just merged (none if the frame merged no boxes)."""
        if self.detections.last_frame_s != time_s:
            return 0
        ids, centres = markers
        up = np.array([self.detections.gcp_up.get(int(i), 0.0) for i in ids])
        points = georeference(self.camera, pose, centres, position_sigma_m=0.0,
                              altitude_sigma_m=self.altitude_sigma_m, plane_up_m=up)
        ok = points.valid
        return self.detections.add_markers(ids[ok], points.east[ok], points.north[ok])

    def _merge_boxes(self, dets, pose: CameraPoseStamp, time_s: float) -> list[MappedPlant]:
        self.frames += 1
        self.last_frame = None
        w, h = self.camera.width_px, self.camera.height_px
        centres, cut = cut_box_centres(dets.xyxy, w, h)
        keep = ~cut | (cut_visible(dets.xyxy, w, h) >= self.cut_visible_frac)
        dets, centres, cut = dets[keep], centres[keep], cut[keep]
        if len(dets) == 0:
            return []
        self.boxes += int((~cut).sum())
        # sigma within the frame only: the pose's GPS error is common to all its boxes, and
        # the map registers the frame against what it already holds (detection_map.py)
        points = georeference(
            self.camera,
            pose,
            centres,
            position_sigma_m=0.0,
            altitude_sigma_m=self.altitude_sigma_m,
            plane_up_m=np.asarray(self.plane_up_m)[dets.class_id],
        )
        ok = points.valid
        if not ok.any():
            return []
        sigma = np.where(cut, np.maximum(points.sigma_m, CUT_SIGMA_M), points.sigma_m)
        self.last_frame = {
            "east": points.east[ok].tolist(), "north": points.north[ok].tolist(),
            "class_id": dets.class_id[ok].tolist(), "confidence": dets.confidence[ok].tolist(),
            "sigma_m": sigma[ok].tolist(), "time_s": float(time_s), "cut": cut[ok].tolist(),
        }
        plants = replay_frame(self.detections, self.last_frame)
        news = []
        for plant in plants:
            if plant is not None and plant.positive and plant.id not in self.reported:
                self.reported.add(plant.id)
                news.append(plant)
        return news

    def finish(self) -> int:
        """The scout has flown: the map re-solved from all its frames at once
        (``DetectionMap.refine``); returns the duplicates folded."""
        return self.detections.refine()
