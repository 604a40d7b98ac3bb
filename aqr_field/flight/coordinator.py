"""The multi-drone coordinator: hands the capture drone its region without blocking anyone.

The capture region is the bounding box of the top-K cells (SPEC: K = 5). Two sources:

- the *prior*: the package's Q-table, ranked by ``max_a Q[s, a]`` (the paper's
  coordinator; available before take-off);
- the *observed* ranking: cells ranked by the positives this flight's scout detected
  in and around them (3x3 cells), the table's value breaking ties.

We chose: the capture drone waits (holding, bounded by ``wait_s`` of its own clock)
for the scout to *produce* a region, which it does once it has visited every cell of
the prior top-K (the value-coverage route flies those first) or finished its route;
when the scout is late (``wait_s`` passes: a slow greedy route, a scout in failsafe,
a real scout without a detector) the capture drone flies the prior region. The wait's
progress is journalled, so a resumed run waits only what was left of it. The
region goes through an ``asyncio.Queue``: the scout never waits for the capture
drone, and the capture drone never waits longer than ``wait_s``.

The capture planner (``capture.policy: planner``) does not take a region: it reads the
detection map as it grows (``ctx.detections``, streamed by the scout). The coordinator
tells it when there is work (the first cluster of ``CLUSTER_MIN`` positives within
``CLUSTER_RADIUS_M``, or any positive once the scout is done) and shares the plants
between capture drones: each drone *claims* the plants of its current tour, a plant
claimed, being visited or already orbited is never offered to another, and nor is a
plant within ``SEPARATION_M`` of another drone's current target (two drones never
orbit side by side). Claims are made and released in one event loop, between awaits,
so no two drones take the same plant, and no drone ever waits for another.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np

from aqr_field.field.geo import GridMap
from aqr_field.flight.journal import Journal
from aqr_field.perception.detection_map import DetectionMap, MappedPlant
from aqr_field.planning.tour import CLUSTER_RADIUS_M, cluster_counts
from aqr_field.policy.qtable import Region, ScoutQTable
from aqr_field.vehicles.base import Clock

__all__ = ["CLUSTER_MIN", "Coordinator", "HANDOVER_WAIT_S", "SEPARATION_M", "WAIT_JOURNAL_S"]

HANDOVER_WAIT_S = 120.0
WAIT_JOURNAL_S = 1.0  # the handover wait's progress is journalled this often (for --resume)
CLUSTER_MIN = 3  # positives within CLUSTER_RADIUS_M of one of them: the first cluster
SEPARATION_M = 8.0  # no drone works a plant this close to another drone's target


class Coordinator:
    def __init__(
        self,
        qtable: ScoutQTable,
        k: int,
        journal: Journal,
        clock: Clock,
        wait_s: float = HANDOVER_WAIT_S,
        detections: DetectionMap | None = None,
    ):
        self.qtable = qtable
        self.k = k
        self.journal = journal
        self.clock = clock
        self.wait_s = wait_s
        self.detected: set[int] = set()
        self.positions: list[tuple[float, float]] = []  # ENU of each positive mapped so far
        self.cell_counts = np.zeros((qtable.rows, qtable.cols))
        self.prior = qtable.top_k_region(k)
        self._prior_cells = set(self.prior.cells)
        self._visited: set[tuple[int, int]] = set()
        self._queue: asyncio.Queue[tuple[str, Region]] = asyncio.Queue()
        self._produced = False
        self.detections = detections if detections is not None else DetectionMap()
        self.scout_finished = False
        self.claims: dict[int, str] = {}  # detection-map plant id -> the drone whose tour has it
        self.targets: dict[str, int] = {}  # drone -> the plant it is visiting now
        self.visited: dict[int, str] = {}  # plant -> the drone that visited (framed, orbited) it

    def add_detections(
        self,
        plants: list[int],
        cell: tuple[int, int] | None,
        positions_enu: list[tuple[float, float]] | None = None,
    ) -> None:
        """The oracle's plants (ids) found from ``cell``, with their ENU positions if known."""
        self.detected.update(plants)
        self.positions.extend(positions_enu or [])
        if cell is not None:
            self.cell_counts[cell[1], cell[0]] += len(plants)

    def add_positions(self, positions_enu: list[tuple[float, float]], grid: GridMap) -> None:
        """Positives mapped at ENU positions (the detection map's), counted in their cells."""
        for e, n in positions_enu:
            self.positions.append((float(e), float(n)))
            cols, rows = grid.field_cell_of_enu(np.array([e]), np.array([n]))
            if cols[0] >= 0:
                self.cell_counts[rows[0], cols[0]] += 1

    def scout_visited(self, cell: tuple[int, int]) -> None:
        self._visited.add(cell)
        if not self._produced and self._prior_cells <= self._visited:
            self._produce("observed")

    def scout_done(self) -> None:
        self.scout_finished = True
        if not self._produced:
            self._produce("observed")

    # ------------------------------------------------------------ streaming (planner)
    def work_ready(self) -> bool:
        """The first cluster is on the map, or the scout is done and found any positive."""
        pos = self.detections.positives()
        if self.scout_finished:
            return bool(pos)
        if len(pos) < CLUSTER_MIN:
            return False
        counts = cluster_counts(np.array([(p.east, p.north) for p in pos]), CLUSTER_RADIUS_M)
        return bool((counts >= CLUSTER_MIN - 1).any())

    async def wait_for(self, ready, clock, bound_s: float, poll_s: float = 1.0) -> bool:
        """Wait (bounded by ``bound_s`` of ``clock``) until ``ready()``; whether it became so."""
        deadline = clock.now() + bound_s
        while not ready():
            if clock.now() >= deadline:
                return False
            await clock.sleep(poll_s)
        return True

    def open_plants(self, drone: str) -> list[MappedPlant]:
        """Positives ``drone`` may plan for: not visited, not another drone's, not beside
        another drone's current target."""
        others = [
            self.detections.plants[t] for d, t in self.targets.items() if d != drone
        ]
        out = []
        for p in self.detections.positives():
            if p.id in self.visited or self.claims.get(p.id, drone) != drone:
                continue
            if any(math.hypot(p.east - o.east, p.north - o.north) < SEPARATION_M for o in others):
                continue
            out.append(p)
        return out

    def claim(self, drone: str, plants: list[int]) -> None:
        """``drone``'s tour is now ``plants``: its older claims are released."""
        for pid in [p for p, d in self.claims.items() if d == drone]:
            del self.claims[pid]
        for pid in plants:
            if self.claims.setdefault(pid, drone) != drone or pid in self.visited:
                raise RuntimeError(f"coordinator: plant {pid} is not {drone}'s to claim")

    def start_visit(self, drone: str, plant: int) -> None:
        if self.claims.get(plant) != drone or plant in self.visited:
            raise RuntimeError(f"coordinator: {drone} may not visit plant {plant}")
        self.targets[drone] = plant
        self.visited[plant] = drone

    def end_visit(self, drone: str) -> None:
        plant = self.targets.pop(drone, None)
        if plant is not None:
            self.claims.pop(plant, None)

    def release(self, drone: str) -> None:
        """``drone`` is done (landing, or a failsafe): its claims go back to the others."""
        self.end_visit(drone)
        self.claim(drone, [])

    def observed_region(self) -> Region:
        """Top-K cells by detections this flight around each cell; the prior breaks ties.

        A cell scores the positives detected in it and its eight neighbours (a 3x3
        box sum), so the K best cells gather around the densest cluster and their
        bounding box stays compact: ranked by their own counts, K cells of a
        scattered outbreak span most of the field, and a 4 m capture camera seeing
        4.6 m x 2.6 m finds little in a 5x5 subgrid that wide.
        """
        counts = np.pad(self.cell_counts, 1)
        rows, cols = self.cell_counts.shape
        clustered = sum(
            counts[dr : dr + rows, dc : dc + cols] for dr in range(3) for dc in range(3)
        )
        q = self.qtable.values.max(axis=1)
        span = float(q.max() - q.min()) or 1.0
        # own detections count a little more than a neighbour's; the table's value < 0.5
        score = clustered.ravel() + 0.5 * self.cell_counts.ravel() + 0.4 * (q - q.min()) / span
        # a table whose every action in cell s is worth score[s] ranks cells by score
        ranked = ScoutQTable(
            np.repeat(score[:, None], 5, axis=1), self.qtable.cols, self.qtable.rows
        )
        return ranked.top_k_region(self.k)

    def _produce(self, source: str) -> None:
        self._produced = True
        if self.cell_counts.sum() > 0:
            region = self.observed_region()
        else:
            source, region = "prior (the scout detected nothing)", self.prior
        self._queue.put_nowait((source, region))

    async def region_for_capture(
        self, resumed: dict | None = None, waited_s: float = 0.0
    ) -> tuple[str, Region]:
        """The region the capture drone should work: produced by the scout, or the prior.

        The wait is journalled as it goes (``handover_wait``, its ``elapsed_s`` every
        ``WAIT_JOURNAL_S``), so a resumed run waits only the rest (``waited_s``: what
        the journal says had elapsed), not the whole ``wait_s`` again.
        """
        if resumed is not None:
            r = resumed["region"]
            return resumed["source"], Region(**{**r, "cells": tuple(map(tuple, r["cells"]))})
        try:
            source, region = self._queue.get_nowait()
        except asyncio.QueueEmpty:
            getter = asyncio.ensure_future(self._queue.get())
            waited = min(max(waited_s, 0.0), self.wait_s)
            while not getter.done() and waited < self.wait_s - 1e-9:
                step = min(WAIT_JOURNAL_S, self.wait_s - waited)
                timer = asyncio.ensure_future(self.clock.sleep(step))
                await asyncio.wait({getter, timer}, return_when=asyncio.FIRST_COMPLETED)
                timer.cancel()
                if not getter.done():
                    waited += step
                    self.journal.write("handover_wait", elapsed_s=round(waited, 3),
                                       wait_s=self.wait_s, time_s=self.clock.now())
            if getter.done():
                source, region = getter.result()
            else:
                getter.cancel()
                source, region = f"prior (scout late after {self.wait_s:g} s)", self.prior
        self.journal.write(
            "region",
            source=source,
            time_s=self.clock.now(),
            region=dataclasses.asdict(region),
        )
        return source, region
