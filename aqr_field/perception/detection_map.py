"""The plant-level detection map: detections from many frames merged into one point per plant.

Each ground point (from georeferencing, ENU metres, with a 1-sigma radius) joins the
nearest mapped plant within the association gate or starts a new one. A plant keeps the
inverse-variance weighted position of its views, the class by confidence-weighted vote,
its best confidence, the number of views and when it was first and last seen. Plants are
hashed into square buckets one gate wide, so a merge looks at nine buckets, not the
whole map (a 1,500-plant field seen in hundreds of frames stays linear).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aqr_field.perception.detections import CLASS_NAMES, POSITIVE_CLASSES

__all__ = ["DetectionMap", "MappedPlant", "GATE_M"]

# plants stand 1.5 m apart along a row and 3.5 m between rows: a view farther than
# this from a mapped plant is another plant
GATE_M = 0.7


@dataclass
class MappedPlant:
    """One plant on the map (ENU metres)."""

    id: int
    east: float
    north: float
    sigma_m: float
    class_id: int
    confidence: float
    views: int
    first_seen_s: float
    last_seen_s: float
    votes: np.ndarray = field(default_factory=lambda: np.zeros(len(CLASS_NAMES)))
    _weight: float = 0.0

    @property
    def class_name(self) -> str:
        return CLASS_NAMES[self.class_id]

    @property
    def positive(self) -> bool:
        return self.class_id in POSITIVE_CLASSES


class DetectionMap:
    """Detections merged per plant; ``version`` counts changes so readers can tell news."""

    def __init__(self, gate_m: float = GATE_M):
        self.gate_m = gate_m
        self.plants: list[MappedPlant] = []
        self.version = 0
        self._buckets: dict[tuple[int, int], list[MappedPlant]] = {}

    def _key(self, east: float, north: float) -> tuple[int, int]:
        return (math.floor(east / self.gate_m), math.floor(north / self.gate_m))

    def add(
        self,
        east: float,
        north: float,
        class_id: int,
        confidence: float,
        sigma_m: float,
        time_s: float,
    ) -> MappedPlant:
        """Merge one georeferenced detection; returns the plant it joined or started."""
        if not all(math.isfinite(v) for v in (east, north, confidence, sigma_m, time_s)):
            raise ValueError("detection map: a non-finite detection")
        plant = self.nearest(east, north, self.gate_m)
        w = 1.0 / max(sigma_m, 1e-3) ** 2
        if plant is None:
            plant = MappedPlant(
                len(self.plants), east, north, sigma_m, class_id, confidence, 1, time_s, time_s
            )
            plant._weight = w
            plant.votes[class_id] += confidence
            self.plants.append(plant)
            self._buckets.setdefault(self._key(east, north), []).append(plant)
        else:
            old_key = self._key(plant.east, plant.north)
            total = plant._weight + w
            plant.east = (plant.east * plant._weight + east * w) / total
            plant.north = (plant.north * plant._weight + north * w) / total
            plant._weight = total
            plant.sigma_m = 1.0 / math.sqrt(total)
            plant.votes[class_id] += confidence
            plant.class_id = int(np.argmax(plant.votes))
            plant.confidence = max(plant.confidence, confidence)
            plant.views += 1
            plant.last_seen_s = max(plant.last_seen_s, time_s)
            new_key = self._key(plant.east, plant.north)
            if new_key != old_key:
                self._buckets[old_key].remove(plant)
                self._buckets.setdefault(new_key, []).append(plant)
        self.version += 1
        return plant

    def nearest(self, east: float, north: float, within_m: float) -> MappedPlant | None:
        """The mapped plant nearest ``(east, north)`` within ``within_m`` (<= 2 gates), or None."""
        best, best_d = None, within_m
        kx, ky = self._key(east, north)
        reach = max(1, math.ceil(within_m / self.gate_m))
        for dx in range(-reach, reach + 1):
            for dy in range(-reach, reach + 1):
                for plant in self._buckets.get((kx + dx, ky + dy), ()):
                    d = math.hypot(plant.east - east, plant.north - north)
                    if d <= best_d:
                        best, best_d = plant, d
        return best

    def positives(self) -> list[MappedPlant]:
        return [p for p in self.plants if p.positive]

    def __len__(self) -> int:
        return len(self.plants)

    def positions(self, positive_only: bool = False) -> np.ndarray:
        """(n, 2) ENU east, north of the mapped plants (only positives if asked)."""
        plants = self.positives() if positive_only else self.plants
        return np.array([(p.east, p.north) for p in plants], dtype=float).reshape(-1, 2)
