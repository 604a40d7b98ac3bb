"""The run's sick plants as a list a crew walks to: id, row, plant in the row, lat/lon, photos.

Read from the run folder alone (``journal.jsonl``, ``mission.yaml``, ``dataset/``):

* the positives are the journal's (``flight.journal.ResumeState``): a camera scout's
  last ``map_refined`` (or its ``mapped`` events, if the run stopped before it), each
  with its *run id* (``flight.plant_ids``), which a ``--resume`` keeps; an oracle
  scout's ``detection`` events, numbered in the order found as its map numbers them,
  at their true positions (``plants.geojson``);
* row and plant number come from the field's planting geometry (``field.planting``);
* the frames that show a plant are the capture and orbit frames whose camera, at the
  pose the dataset recorded, boxes it (a diseased or dead plant of the simulator's
  nominal size), ranked by that box's AQR (Eq. 4), best first.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aqr_field.dataset.layout import read_index
from aqr_field.errors import AqrError, ConfigError
from aqr_field.field.aqr import aqr_score
from aqr_field.field.camera import Camera, project_plants
from aqr_field.field.geo import GridMap
from aqr_field.field.planting import Planting, planting_of
from aqr_field.flight.journal import JOURNAL, ResumeState, read_journal
from aqr_field.mission import Mission, load_mission
from aqr_field.perception.map_files import TRUTH_FILE, read_points
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import DEAD, DISEASED, STAGE_SIZE_M

__all__ = ["SickPlant", "PlantList", "FrameRef", "plant_list"]

FRAME_SOURCES = ("capture", "orbit")  # the close-up frames; scout frames are 15 m overviews


@dataclass(frozen=True)
class FrameRef:
    """One dataset frame that shows a plant: its id, the AQR of the plant's box in it and
    the image (relative to dataset/; None for an index-only frame)."""

    frame_id: str
    aqr: float
    image: str | None


@dataclass
class SickPlant:
    """One positive plant: run id, 1-based row and plant number, position, class, frames."""

    id: int
    row: int
    plant: int
    lat: float
    lon: float
    east_m: float
    north_m: float
    class_name: str
    confidence: float
    sigma_m: float | None
    frames: list[FrameRef] = field(default_factory=list)

    @property
    def label(self) -> str:
        """``m00012``: the name the run's frames and visits give the plant."""
        return f"m{self.id:05d}"


@dataclass
class PlantList:
    """The positives of one run, by row then plant, with what they were read from."""

    run_dir: Path
    mission: Mission
    grid: GridMap
    planting: Planting
    plants: list[SickPlant]
    sensor: str  # "camera" or "oracle"


def _positives(root: Path, events: list[dict], grid: GridMap) -> tuple[list[dict], str]:
    """Each positive as ``{"id", "enu", "class", "confidence", "sigma_m"}``, and the sensor."""
    try:
        state = ResumeState.from_events(events)
    except ConfigError as err:
        why = str(err).replace("this run cannot be resumed", "cannot list its plants")
        raise AqrError(why) from None
    if state.mapped:
        return [p for p in state.mapped.values() if p["class"] != "healthy"], "camera"
    found = list(dict.fromkeys(p for kind, _, new in state.scout_log if kind == "detection"
                               for p in new))
    if not found:
        return [], "camera"
    truth = root / TRUTH_FILE
    if not truth.exists():
        raise AqrError(f"{root}: an oracle scout's plants are placed by {TRUTH_FILE}, "
                       "which is missing")
    enu, classes = read_points(truth, grid)
    if max(found) >= len(classes):
        raise AqrError(f"{truth}: holds {len(classes)} plants, the journal names plant "
                       f"{max(found)}")
    return [{"id": k, "enu": list(enu[p]), "class": classes[p], "confidence": 1.0,
             "sigma_m": 0.0} for k, p in enumerate(found)], "oracle"


@dataclass(frozen=True)
class _NominalPlants:
    """The mapped positives as a plant map (``field.camera.PlantMap``) of the simulator's
    nominal diseased and dead sizes: the camera model boxes them in each frame."""

    x_m: np.ndarray
    y_m: np.ndarray
    stage: np.ndarray

    @property
    def height_m(self) -> np.ndarray:
        return STAGE_SIZE_M[self.stage, 0]

    @property
    def canopy_radius_m(self) -> np.ndarray:
        return STAGE_SIZE_M[self.stage, 1]


def _frames_showing(records: list[dict], east: np.ndarray, north: np.ndarray,
                    classes: list[str]) -> list[list[FrameRef]]:
    """For each plant, the capture/orbit frames its box is in (at least the SPEC's 0.5 % of
    the image), each with the Eq. 4 AQR of that box, best first."""
    shown: list[list[FrameRef]] = [[] for _ in east]
    plants = _NominalPlants(east, north, np.array([DEAD if c == "dead" else DISEASED
                                                    for c in classes], dtype=int))
    for r in records:
        pose = r.get("pose")
        if r.get("source") not in FRAME_SOURCES or not isinstance(pose, dict) or not len(east):
            continue
        try:
            camera = Camera(int(r.get("width") or 1920), int(r.get("height") or 1080))
            boxes = project_plants(camera, CameraPoseStamp(**pose), plants)
        except (TypeError, ValueError):
            continue  # a record without a whole pose shows nothing
        for b in boxes:
            shown[b.plant_id].append(FrameRef(str(r["frame_id"]),
                                              float(aqr_score(b.cx, b.cy, b.w, b.h)),
                                              r.get("image")))
    return [sorted(s, key=lambda f: (-f.aqr, f.frame_id)) for s in shown]


def plant_list(run_dir: str | Path) -> PlantList:
    """The positives of the run in ``run_dir`` (``AqrError`` when it is not a flight's)."""
    root = Path(run_dir)
    if not (root / JOURNAL).is_file():
        raise AqrError(f"{root}: no {JOURNAL}; not a flight's run folder")
    if not (root / "mission.yaml").is_file():
        raise AqrError(f"{root}: no mission.yaml; the field (rows, lat/lon) is unknown")
    mission = load_mission(root / "mission.yaml")
    grid = mission.grid_map()
    planting = planting_of(mission.field, grid)
    positives, sensor = _positives(root, read_journal(root / JOURNAL), grid)
    en = np.array([p["enu"] for p in positives], float).reshape(-1, 2)
    lat, lon, _ = grid.enu_to_geodetic(en[:, 0], en[:, 1])
    u, v = grid.enu_to_field(en[:, 0], en[:, 1])
    rows, slots = planting.row_and_plant(u, v)
    records = read_index(root / "dataset", strict=False) if (
        root / "dataset" / "index.jsonl").exists() else []
    frames = _frames_showing(records, en[:, 0], en[:, 1], [p["class"] for p in positives])
    plants = [
        SickPlant(id=int(p["id"]), row=int(rows[k]), plant=int(slots[k]),
                  lat=float(np.atleast_1d(lat)[k]), lon=float(np.atleast_1d(lon)[k]),
                  east_m=float(en[k, 0]), north_m=float(en[k, 1]), class_name=str(p["class"]),
                  confidence=float(p["confidence"]),
                  sigma_m=None if p.get("sigma_m") is None else float(p["sigma_m"]),
                  frames=frames[k])
        for k, p in enumerate(positives)
    ]
    plants.sort(key=lambda p: (p.row, p.plant, p.id))
    return PlantList(root, mission, grid, planting, plants, sensor)
