"""The plant-level detection map: detections from many frames merged into one entry per plant.

A scout frame's ground points share one error: the GPS bias of the pose they were
georeferenced from (1.5 m, wandering over ~30 s), far larger than the geometry's own
(about 0.1 m) and the 1.5 m between plants in a row. So a frame is merged as a whole
(``add_frame``):

1. **Registration.** The frame's offset against the map (this frame's bias minus the
   map's) is predicted from the last frame's as a Gauss-Markov process (relaxing to the
   mean offset over ``tau``, its variance growing at the bias's rate) and measured by the
   frame's boxes against the mapped plants near them: candidate offsets voted for by
   box-entry pairs, scored by a Gaussian kernel on the residuals less the prediction's
   penalty (``_register``), the best refined by its pairs. Consecutive frames overlap,
   so the chain holds the map together as the bias wanders: a revisit lands on the
   plant's entry instead of beside it.
2. **Association.** The shifted points are assigned to entries one-to-one per frame
   (two boxes of one frame are two plants), gated by Mahalanobis distance (chi-square
   99 %, 2 dof) with the relative sigmas and at most ``GATE_M``; the rest start entries.
3. **Fusion.** An entry keeps the inverse-variance weighted position of its views, the
   summed confidence per class (class by vote), its best confidence, views, first and
   last seen. A positive is *confirmed*, counted by ``positives()``, once its diseased
   and dead confidence sum to ``CONFIRM_EVIDENCE``.
4. **Anchoring.** The map is held in the first frame's bias. The bias is zero-mean, so
   the mean of the frames' offsets estimates the map's own (its accuracy grows with the
   flight: ``bias_sigma / sqrt(1 + T / (2 tau))`` per axis); public positions carry that
   correction, re-applied when it moves by ``REANCHOR_M``. A constant bias cannot be
   seen this way: without a surveyed reference no map can be better than the bias's
   average over the flight.

``add`` merges one point on its own (the oracle's true positions, a resumed run's
journal): nearest entry within ``GATE_M``, no registration.

Entries are hashed into square buckets one gate wide (map-frame coordinates), so a
merge looks at a few buckets, not the whole map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from aqr_field.perception.detections import CLASS_NAMES, POSITIVE_CLASSES

__all__ = [
    "CONFIRM_EVIDENCE",
    "DetectionMap",
    "GATE_M",
    "MappedPlant",
    "REGISTER_GATE_M",
]

# plants stand 1.5 m apart along a row and 3.5 m between rows: a view farther than
# this from a mapped plant (after registration) is another plant
GATE_M = 0.7
REGISTER_GATE_M = 0.7  # margin around a frame's predicted extent for the entries it may meet
SEARCH_M = 1.4  # candidate offsets this far from the prediction (~3 sigma of 1.5 s of bias)
INLIER_M = 0.3  # a box paired with an entry to measure the offset
MATCH_SCALE_M = 0.12  # a box's residual against its own plant's entry (a neighbour's: ~1.5 m,
# or, on the lattice's alias, the two plants' jitter: 0.2 m); scores candidate offsets
POSITIVE_VOTE = 3.0
REGISTER_SIGMA_FLOOR_M = 0.15  # a frame's measured offset: no better than this
CHI2_2DOF_99 = 9.21
RELATIVE_SIGMA_FLOOR_M = 0.15  # box centre vs plant centre: height and canopy shape
CONFIRM_EVIDENCE = 0.25  # summed positive confidence: one box at the detector's threshold
REANCHOR_M = 0.1


@dataclass
class MappedPlant:
    """One plant on the map (ENU metres; ``sigma_m`` includes the map's anchoring error)."""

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
    confirmed: bool = False
    _map_e: float = 0.0  # position in the map's own frame (before anchoring)
    _map_n: float = 0.0
    _weight: float = 0.0

    @property
    def class_name(self) -> str:
        return CLASS_NAMES[self.class_id]

    @property
    def positive(self) -> bool:
        return self.class_id in POSITIVE_CLASSES and self.confirmed


class DetectionMap:
    """Detections merged per plant; ``version`` counts changes so readers can tell news.

    ``bias_sigma_m`` and ``bias_tau_s`` are the GPS bias's (the mission's ``sim.gps``,
    which the position filter uses too); ``confirm`` is ``CONFIRM_EVIDENCE``.
    """

    def __init__(
        self,
        gate_m: float = GATE_M,
        *,
        bias_sigma_m: float = 1.5,
        bias_tau_s: float = 30.0,
        confirm: float = CONFIRM_EVIDENCE,
    ):
        self.gate_m = gate_m
        self.bias_sigma_m = bias_sigma_m
        self.bias_tau_s = bias_tau_s
        self.confirm = confirm
        self.plants: list[MappedPlant] = []
        self.version = 0
        self._buckets: dict[tuple[int, int], list[MappedPlant]] = {}
        # the frame-offset filter (per axis, isotropic) and the anchoring
        self._offset = np.zeros(2)
        self._offset_var = 0.0
        self._offset_time: float | None = None
        self._offset_sum = np.zeros(2)
        self._frames = 0
        self._first_s = self._last_s = 0.0
        self._anchor = np.zeros(2)  # added to map-frame positions for the public ones
        self.registered = 0  # frames whose offset was measured against the map
        self._positives: list[MappedPlant] = []
        self._positives_version = -1

    # ------------------------------------------------------------ geometry helpers
    def _key(self, east: float, north: float) -> tuple[int, int]:
        return (math.floor(east / self.gate_m), math.floor(north / self.gate_m))

    def _near(self, lo: np.ndarray, hi: np.ndarray) -> list[MappedPlant]:
        """Entries whose map-frame position may lie in the box ``lo..hi``."""
        k0, k1 = self._key(*lo), self._key(*hi)
        out: list[MappedPlant] = []
        for kx in range(k0[0], k1[0] + 1):
            for ky in range(k0[1], k1[1] + 1):
                out.extend(self._buckets.get((kx, ky), ()))
        return out

    @property
    def anchor_sigma_m(self) -> float:
        """1-sigma (per axis) of the map's anchoring: the bias's average over the flight
        (0 before any frame: points added on their own are where they are said to be)."""
        if self._frames == 0:
            return 0.0
        span = self._last_s - self._first_s
        return self.bias_sigma_m / math.sqrt(1.0 + span / (2.0 * self.bias_tau_s))

    def _anchor_var(self) -> float:
        return self.anchor_sigma_m**2

    # ------------------------------------------------------------ merging
    def _start(self, e: float, n: float, class_id: int, confidence: float, var: float,
               time_s: float) -> MappedPlant:
        plant = MappedPlant(len(self.plants), e + self._anchor[0], n + self._anchor[1],
                            math.sqrt(var + self._anchor_var()), class_id, confidence, 1,
                            time_s, time_s)
        plant._map_e, plant._map_n, plant._weight = e, n, 1.0 / var
        plant.votes[class_id] += confidence
        self._confirm(plant)
        self.plants.append(plant)
        self._buckets.setdefault(self._key(e, n), []).append(plant)
        return plant

    def _fuse(self, plant: MappedPlant, e: float, n: float, class_id: int, confidence: float,
              var: float, time_s: float) -> None:
        old_key = self._key(plant._map_e, plant._map_n)
        w = 1.0 / var
        total = plant._weight + w
        plant._map_e = (plant._map_e * plant._weight + e * w) / total
        plant._map_n = (plant._map_n * plant._weight + n * w) / total
        plant._weight = total
        plant.east = plant._map_e + self._anchor[0]
        plant.north = plant._map_n + self._anchor[1]
        plant.sigma_m = math.sqrt(1.0 / total + self._anchor_var())
        plant.votes[class_id] += confidence
        plant.class_id = int(np.argmax(plant.votes))
        self._confirm(plant)
        plant.confidence = max(plant.confidence, confidence)
        plant.views += 1
        plant.first_seen_s = min(plant.first_seen_s, time_s)
        plant.last_seen_s = max(plant.last_seen_s, time_s)
        new_key = self._key(plant._map_e, plant._map_n)
        if new_key != old_key:
            self._buckets[old_key].remove(plant)
            self._buckets.setdefault(new_key, []).append(plant)

    def _confirm(self, plant: MappedPlant) -> None:
        plant.confirmed = float(plant.votes[list(POSITIVE_CLASSES)].sum()) >= self.confirm

    def add(
        self,
        east: float,
        north: float,
        class_id: int,
        confidence: float,
        sigma_m: float,
        time_s: float,
    ) -> MappedPlant:
        """Merge one detection at a known position; returns the plant it joined or started."""
        if not all(math.isfinite(v) for v in (east, north, confidence, sigma_m, time_s)):
            raise ValueError("detection map: a non-finite detection")
        e, n = east - self._anchor[0], north - self._anchor[1]
        plant = self.nearest(east, north, self.gate_m)
        var = max(sigma_m, 1e-3) ** 2
        if plant is None:
            plant = self._start(e, n, class_id, confidence, var, time_s)
        else:
            self._fuse(plant, e, n, class_id, confidence, var, time_s)
        self.version += 1
        return plant

    def add_frame(
        self,
        east: np.ndarray,
        north: np.ndarray,
        class_id: np.ndarray,
        confidence: np.ndarray,
        sigma_m: np.ndarray,
        time_s: float,
    ) -> list[MappedPlant]:
        """Merge one frame's ground points (``sigma_m``: their error *within* the frame,
        without the pose's GPS error); returns the entry of each point, in order."""
        pts = np.column_stack([np.asarray(east, float), np.asarray(north, float)]).reshape(-1, 2)
        conf = np.asarray(confidence, dtype=float).reshape(-1)
        var = np.maximum(np.asarray(sigma_m, float).reshape(-1), RELATIVE_SIGMA_FLOOR_M) ** 2
        if not (np.isfinite(pts).all() and np.isfinite(conf).all() and np.isfinite(var).all()
                and math.isfinite(time_s)):
            raise ValueError("detection map: a non-finite detection")
        offset, offset_var = self._predict_offset(time_s)
        plants: list[MappedPlant] = []
        if len(pts):
            lo = pts.min(axis=0) - offset - 2 * REGISTER_GATE_M
            hi = pts.max(axis=0) - offset + 2 * REGISTER_GATE_M
            plants = self._near(lo, hi)
        if plants:
            pos = np.isin(np.asarray(class_id).reshape(-1), POSITIVE_CLASSES)
            offset, offset_var = self._register(pts, var, pos, plants, offset, offset_var)
        self._offset, self._offset_var, self._offset_time = offset, offset_var, time_s
        if self._frames == 0:
            self._first_s = time_s
        self._frames += 1
        self._last_s = max(self._last_s, time_s)
        self._offset_sum += offset
        out = self._associate(pts - offset, var, np.asarray(class_id, int).reshape(-1), conf,
                              plants, time_s)
        self._reanchor()
        self.version += 1
        return out

    def _predict_offset(self, time_s: float) -> tuple[np.ndarray, float]:
        """The frame's offset before its boxes: the last one, relaxed toward the mean
        offset (the bias is zero-mean Gauss-Markov: it forgets at ``exp(-dt / tau)``)."""
        if self._offset_time is None:
            return np.zeros(2), 0.0  # the first frame defines the map's frame
        a = math.exp(-max(0.0, time_s - self._offset_time) / self.bias_tau_s)
        mean = self._offset_sum / self._frames
        var = a * a * self._offset_var + (1.0 - a * a) * self.bias_sigma_m**2
        return mean + a * (self._offset - mean), var

    def _register(self, pts, var, pos, plants, offset, offset_var):
        """The frame's offset from its boxes paired with mapped plants (and the prediction).

        Plants stand on a lattice (1.5 m along a row), so the nearest entry from the
        predicted offset can be the neighbour: candidate offsets are voted for by every
        box-entry pair within ``SEARCH_M`` of the prediction; a candidate scores each box
        by its best entry, ``exp(-d^2 / 2 MATCH_SCALE_M^2)``, ``POSITIVE_VOTE`` times
        where a positive box meets a positive entry (disease is sparse, so it pins the
        pattern), less the prediction's penalty; the best is refined as the prior and
        its pairs' (within ``INLIER_M``) inverse-variance mean, worth at most
        ``REGISTER_SIGMA_FLOOR_M``.
        """
        if offset_var <= 0:
            return offset, offset_var
        ref = np.array([(p._map_e, p._map_n) for p in plants])
        ref_var = np.array([1.0 / p._weight for p in plants])
        ref_pos = np.array([p.votes[list(POSITIVE_CLASSES)].sum() > p.votes[0] for p in plants])
        cand = (pts[:, None, :] - ref[None, :, :]).reshape(-1, 2)
        cand = cand[np.linalg.norm(cand - offset, axis=1) <= SEARCH_M]
        if len(cand) == 0:
            return offset, offset_var
        weight = np.where(pos[:, None] & ref_pos[None, :], POSITIVE_VOTE, 1.0)  # (n, m)
        # residual of box i against entry j under candidate k: pts_i - cand_k - ref_j
        res = pts[None, :, None, :] - cand[:, None, None, :] - ref[None, None, :, :]
        d = np.linalg.norm(res, axis=3)  # (k, n, m)
        explained = (weight[None] * np.exp(-0.5 * (d / MATCH_SCALE_M) ** 2)).max(axis=2).sum(axis=1)
        penalty = ((cand - offset) ** 2).sum(axis=1) / (2.0 * offset_var)
        best = cand[int(np.argmax(explained - penalty))]
        near = np.linalg.norm((pts - best)[:, None, :] - ref[None, :, :], axis=2)
        ok = near <= INLIER_M
        if not ok.any():
            return offset, offset_var
        rows, cols = linear_sum_assignment(np.where(ok, near, 1e6))
        keep = ok[rows, cols]
        rows, cols = rows[keep], cols[keep]
        w = 1.0 / (var[rows] + ref_var[cols])
        prior_info = 1.0 / offset_var
        info = min(float(w.sum()), 1.0 / REGISTER_SIGMA_FLOOR_M**2)
        w = w * (info / float(w.sum()))
        resid = pts[rows] - ref[cols]
        offset = (prior_info * offset + (w[:, None] * resid).sum(axis=0)) / (prior_info + info)
        self.registered += 1
        return offset, 1.0 / (prior_info + info)

    def _associate(self, pts, var, class_id, conf, plants, time_s) -> list[MappedPlant]:
        out: list[MappedPlant | None] = [None] * len(pts)
        if plants and len(pts):
            ref = np.array([(p._map_e, p._map_n) for p in plants])
            ref_var = np.array([1.0 / p._weight for p in plants])
            diff = pts[:, None, :] - ref[None, :, :]
            d2 = (diff**2).sum(axis=2)
            s = var[:, None] + ref_var[None, :] + self._offset_var
            ok = (d2 / s <= CHI2_2DOF_99) & (d2 <= self.gate_m**2)
            if ok.any():
                rows, cols = linear_sum_assignment(np.where(ok, d2 / s, 1e6))
                for r, c in zip(rows, cols, strict=True):
                    if ok[r, c]:
                        self._fuse(plants[c], pts[r, 0], pts[r, 1], int(class_id[r]),
                                   float(conf[r]), float(var[r]), time_s)
                        out[r] = plants[c]
        for r in range(len(pts)):
            if out[r] is None:
                out[r] = self._start(float(pts[r, 0]), float(pts[r, 1]), int(class_id[r]),
                                     float(conf[r]), float(var[r]), time_s)
        return out  # type: ignore[return-value]

    def _reanchor(self) -> None:
        """Public positions follow the map's anchoring when it moves by ``REANCHOR_M``."""
        anchor = self._offset_sum / max(self._frames, 1)
        if np.hypot(*(anchor - self._anchor)) >= REANCHOR_M:
            self._anchor = anchor
            a2 = self._anchor_var()
            for p in self.plants:
                p.east, p.north = p._map_e + anchor[0], p._map_n + anchor[1]
                p.sigma_m = math.sqrt(1.0 / p._weight + a2)

    # ------------------------------------------------------------ reading
    def nearest(self, east: float, north: float, within_m: float) -> MappedPlant | None:
        """The mapped plant nearest ``(east, north)`` within ``within_m`` (<= 2 gates), or None."""
        best, best_d = None, within_m
        kx, ky = self._key(east - self._anchor[0], north - self._anchor[1])
        reach = max(1, math.ceil(within_m / self.gate_m))
        for dx in range(-reach, reach + 1):
            for dy in range(-reach, reach + 1):
                for plant in self._buckets.get((kx + dx, ky + dy), ()):
                    d = math.hypot(plant.east - east, plant.north - north)
                    if d <= best_d:
                        best, best_d = plant, d
        return best

    def positives(self) -> list[MappedPlant]:
        """The confirmed positives (diseased or dead by vote, with enough evidence); a new
        list each call, rebuilt only when the map changed (the live view asks every step)."""
        if self._positives_version != self.version:
            self._positives = [p for p in self.plants if p.positive]
            self._positives_version = self.version
        return list(self._positives)

    def __len__(self) -> int:
        return len(self.plants)

    def positions(self, positive_only: bool = False) -> np.ndarray:
        """(n, 2) ENU east, north of the mapped plants (only positives if asked)."""
        plants = self.positives() if positive_only else self.plants
        return np.array([(p.east, p.north) for p in plants], dtype=float).reshape(-1, 2)
