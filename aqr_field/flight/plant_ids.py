"""The run's ids of mapped plants: one id per plant across a run and its ``--resume``s.

The capture planner names visits, orbits and frames (``visit-m00012``) by plant. A
fresh run's ids are its detection map's, and so are those of a map a resume rebuilt as
it was (a camera's journalled frames replayed, the oracle's positives in the order
found). A map rebuilt from a journal's positives only (one from before camera frames
were journalled) has other map ids: there, each restored plant keeps the id the journal
gave it, and a plant first mapped after the resume is numbered past every id the run
has used, so no name of the killed run is given to another plant.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["PlantIds"]


@dataclass
class PlantIds:
    """Detection-map id <-> run id (identity for a fresh run and for a map rebuilt as it was)."""

    restored: dict[int, int] = field(default_factory=dict)  # rebuilt map id -> run id
    offset: int = 0  # a plant mapped after the resume: its map id + offset

    def __post_init__(self) -> None:
        self._by_run: dict[int, int] = {}
        for map_id, run_id in sorted(self.restored.items()):
            self._by_run.setdefault(run_id, map_id)

    @classmethod
    def rebuilt(cls, restored: dict[int, int], map_size: int, used: int) -> PlantIds:
        """The ids of a map rebuilt with ``map_size`` entries, ``restored`` (map id -> run
        id) among them, after a journal whose largest plant id was ``used`` (-1: none).

        Where the rebuilt map kept every id (the oracle's), new plants keep numbering
        on as the uninterrupted run's would; else they start past ``used``.
        """
        kept = restored == {k: k for k in range(map_size)} and used < map_size
        return cls(dict(restored), 0 if kept else used + 1)

    def run_id(self, map_id: int) -> int:
        """The run's id of detection-map entry ``map_id``."""
        return self.restored.get(map_id, map_id + self.offset)

    def map_id(self, run_id: int) -> int | None:
        """The detection-map entry the run calls ``run_id``; None if it is not on this map."""
        if run_id in self._by_run:
            return self._by_run[run_id]
        k = run_id - self.offset
        return k if k >= 0 and k not in self.restored else None
