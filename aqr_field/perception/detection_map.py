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
from scipy import sparse
from scipy.optimize import linear_sum_assignment
from scipy.sparse.linalg import spsolve
from scipy.spatial import cKDTree

from aqr_field.perception.detections import CLASS_NAMES, POSITIVE_CLASSES
from aqr_field.perception.gcp import Registration, fit_registration

__all__ = [
    "CONFIRM_EVIDENCE",
    "DetectionMap",
    "GATE_M",
    "MappedPlant",
    "REGISTER_GATE_M",
]

# the gates scale with the planting (``plant_spacing_m``); these are today's 1.5 m along
# a row: a view farther than GATE_M from a mapped plant (after registration) is another
PLANT_SPACING_M = 1.5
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
REFINE_WHITE_M = 0.1  # a frame's pose error beside the bias (the filter's jitter, altitude)
REFINE_ROBUST = 2.5  # a view's residual past this many sigmas is down-weighted (Huber)
REFINE_ITERATIONS = 3
DUPLICATE_M = 0.5  # two refined entries this close, never in one frame together: one plant
GCP_SIGMA_M = 0.1  # a marker's centre georeferenced within its frame (per axis)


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
    merged_into: int | None = None  # a duplicate ``refine`` folded into another entry
    _map_e: float = 0.0  # position in the map's own frame (before anchoring)
    _map_n: float = 0.0
    _weight: float = 0.0

    @property
    def class_name(self) -> str:
        return CLASS_NAMES[self.class_id]

    @property
    def positive(self) -> bool:
        return self.class_id in POSITIVE_CLASSES and self.confirmed and self.merged_into is None


class DetectionMap:
    """Detections merged per plant; ``version`` counts changes so readers can tell news.

    ``bias_sigma_m`` and ``bias_tau_s`` are the GPS bias's (the mission's ``gps:``,
    which the position filter uses too); ``confirm`` is ``CONFIRM_EVIDENCE``;
    ``plant_spacing_m`` (the mission's ``field.plant_spacing_m``) caps the association
    gate and the registration's margin at one spacing and the duplicate radius at two
    thirds of one (the registration's search, ``SEARCH_M``, is the bias's reach between
    frames, not the planting's: its lattice aliases are told apart by the kernel).
    """

    def __init__(
        self,
        gate_m: float | None = None,
        *,
        bias_sigma_m: float = 1.5,
        bias_tau_s: float = 30.0,
        confirm: float = CONFIRM_EVIDENCE,
        plant_spacing_m: float = PLANT_SPACING_M,
    ):
        # capped by the spacing, not scaled with it: within a spacing the per-frame
        # one-to-one assignment and the chi-square gate tell neighbours apart, and a gate
        # under ~5 sigma of a view's noise splits plants (0.33 m at 0.7 m spacing: 14-20
        # duplicates of 148 plants in tests/test_detection_map.py's dense block; 0.7 m: 0)
        self.plant_spacing_m = plant_spacing_m
        self.gate_m = min(GATE_M, plant_spacing_m) if gate_m is None else gate_m
        self.register_gate_m = min(REGISTER_GATE_M, plant_spacing_m)
        self.duplicate_m = min(DUPLICATE_M, DUPLICATE_M / PLANT_SPACING_M * 2 * plant_spacing_m)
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
        # every frame's views as merged (GPS-frame points, variance, entry), for ``refine``
        self._view_frame: list[np.ndarray] = []
        self._view_pts: list[np.ndarray] = []
        self._view_var: list[np.ndarray] = []
        self._view_entry: list[np.ndarray] = []
        self._frame_times: list[float] = []
        self._late_views: list[tuple] = []  # (frame, GPS-frame point, variance, entry)
        # cut views no entry took: (GPS-frame point, map-frame point, var, class, conf,
        # time, frame), each waiting for a second one
        self._waiting: list[tuple] = []
        # ground control points: surveyed ENU per marker id, and each sighting as
        # (frame, id, GPS-frame point, map-frame point when seen)
        self.gcps: dict[int, np.ndarray] = {}
        self.gcp_up: dict[int, float] = {}
        self._gcp_views: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.registration: Registration | None = None  # the refined map's, to the markers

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
        """1-sigma (per axis) of the map's anchoring: the bias's average over the flight,
        or the markers' when ground control points were seen (0 before any frame: points
        added on their own are where they are said to be)."""
        if self._frames == 0:
            return 0.0
        if self._gcp_views:
            return GCP_SIGMA_M / math.sqrt(len({v[1] for v in self._gcp_views}))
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
        cut: np.ndarray | None = None,
    ) -> list[MappedPlant | None]:
        """Merge one frame's ground points (``sigma_m``: their error *within* the frame,
        without the pose's GPS error); returns the entry of each point, in order.

        Points from boxes ``cut`` by the image edge (their centres estimated) take no
        part in the registration and start no entry on their own: one joins a mapped
        plant, or waits as a candidate until a cut view from another frame meets it
        (then the two start an entry), and is None in the result meanwhile.
        """
        pts = np.column_stack([np.asarray(east, float), np.asarray(north, float)]).reshape(-1, 2)
        conf = np.asarray(confidence, dtype=float).reshape(-1)
        var = np.maximum(np.asarray(sigma_m, float).reshape(-1), RELATIVE_SIGMA_FLOOR_M) ** 2
        cut = np.zeros(len(pts), bool) if cut is None else np.asarray(cut, bool).reshape(-1)
        if not (np.isfinite(pts).all() and np.isfinite(conf).all() and np.isfinite(var).all()
                and math.isfinite(time_s)):
            raise ValueError("detection map: a non-finite detection")
        offset, offset_var = self._predict_offset(time_s)
        plants: list[MappedPlant] = []
        if len(pts):
            lo = pts.min(axis=0) - offset - 2 * self.register_gate_m
            hi = pts.max(axis=0) - offset + 2 * self.register_gate_m
            plants = self._near(lo, hi)
        whole = ~cut
        if plants and whole.any():
            pos = np.isin(np.asarray(class_id).reshape(-1), POSITIVE_CLASSES)
            offset, offset_var = self._register(pts[whole], var[whole], pos[whole], plants,
                                                offset, offset_var)
        self._offset, self._offset_var, self._offset_time = offset, offset_var, time_s
        if self._frames == 0:
            self._first_s = time_s
        self._frames += 1
        self._last_s = max(self._last_s, time_s)
        self._offset_sum += offset
        class_id = np.asarray(class_id, int).reshape(-1)
        out: list[MappedPlant | None] = [None] * len(pts)
        frame_no = len(self._frame_times)
        self._frame_times.append(time_s)
        taken: set[int] = set()
        for i, plant in zip(np.flatnonzero(whole), self._associate(
                pts[whole] - offset, var[whole], class_id[whole], conf[whole], plants, time_s),
                strict=True):
            out[i] = plant
            taken.add(plant.id)
        free = [p for p in plants if p.id not in taken]
        idx = np.flatnonzero(cut)
        for i, plant in zip(idx, self._associate(pts[cut] - offset, var[cut], class_id[cut],
                                                 conf[cut], free, time_s, start=False),
                            strict=True):
            out[i] = plant if plant is not None else self._candidate(
                pts[i], pts[i] - offset, var[i], int(class_id[i]), float(conf[i]), time_s,
                frame_no)
        joined = np.array([p is not None for p in out], bool)
        self._view_frame.append(np.full(int(joined.sum()), frame_no))
        self._view_pts.append(pts[joined])
        self._view_var.append(var[joined])
        self._view_entry.append(np.array([p.id for p in out if p is not None], dtype=int))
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

    def _candidate(self, gps_pt, pt, var, class_id, confidence, time_s,
                   frame_no) -> MappedPlant | None:
        """A cut view no entry took: with a waiting one from another frame within the gate
        it starts an entry (both views), else it waits; returns the entry or None."""
        if self._waiting:
            at = np.array([w[1] for w in self._waiting])
            d2 = ((at - pt) ** 2).sum(axis=1)
            s = np.array([w[2] for w in self._waiting]) + var
            ok = (d2 <= self.gate_m**2) & (d2 / s <= CHI2_2DOF_99)
            ok &= np.array([w[6] != frame_no for w in self._waiting])
            if ok.any():
                k = int(np.argmin(np.where(ok, d2 / s, np.inf)))
                w_gps, w_pt, w_var, w_cls, w_conf, w_time, w_frame = self._waiting.pop(k)
                plant = self._start(float(w_pt[0]), float(w_pt[1]), w_cls, w_conf, w_var, w_time)
                self._fuse(plant, float(pt[0]), float(pt[1]), class_id, confidence, var, time_s)
                self._late_views.append((w_frame, w_gps, w_var, plant.id))
                return plant
        self._waiting.append((gps_pt, pt, var, class_id, confidence, time_s, frame_no))
        return None

    def _associate(self, pts, var, class_id, conf, plants, time_s,
                   start: bool = True) -> list[MappedPlant | None]:
        """Points assigned one-to-one to ``plants``; the rest start entries (``start``)
        or stay None."""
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
            if out[r] is None and start:
                out[r] = self._start(float(pts[r, 0]), float(pts[r, 1]), int(class_id[r]),
                                     float(conf[r]), float(var[r]), time_s)
        return out

    def set_gcps(self, points) -> None:
        """The field's ground control points: (id, east, north, up) each, ENU metres."""
        self.gcps = {int(i): np.array([e, n], float) for i, e, n, _ in points}
        self.gcp_up = {int(i): float(u) for i, _, _, u in points}

    @property
    def gcp_sightings(self) -> dict[int, int]:
        """Sightings merged per ground control marker id."""
        out: dict[int, int] = {}
        for _, marker, _, _ in self._gcp_views:
            out[marker] = out.get(marker, 0) + 1
        return out

    @property
    def last_frame_s(self) -> float | None:
        """The time of the frame ``add_frame`` merged last (None before any)."""
        return self._frame_times[-1] if self._frame_times else None

    def add_markers(self, ids: np.ndarray, east: np.ndarray, north: np.ndarray) -> int:
        """Sightings of ground control markers in the frame ``add_frame`` merged last
        (their GPS-frame ground points); returns how many are surveyed markers. From the
        first, the map is anchored to them instead of to the mean offset."""
        if not self._frame_times:
            return 0
        frame = len(self._frame_times) - 1
        kept = 0
        for i, e, n in zip(np.asarray(ids, int).reshape(-1), np.asarray(east, float).reshape(-1),
                           np.asarray(north, float).reshape(-1), strict=True):
            if int(i) in self.gcps and math.isfinite(e) and math.isfinite(n):
                x = np.array([e, n])
                self._gcp_views.append((frame, int(i), x, x - self._offset))
                kept += 1
        if kept:
            self._reanchor()
            self.version += 1
        return kept

    def _reanchor(self) -> None:
        """Public positions follow the map's anchoring when it moves by ``REANCHOR_M``:
        the markers' (their surveyed positions less their map-frame ones, averaged) once
        one was seen, else the mean of the frames' offsets."""
        if self._gcp_views:
            anchor = np.mean([self.gcps[i] - m for _, i, _, m in self._gcp_views], axis=0)
        else:
            anchor = self._offset_sum / max(self._frames, 1)
        if np.hypot(*(anchor - self._anchor)) >= REANCHOR_M:
            self._anchor = anchor
            a2 = self._anchor_var()
            for p in self.plants:
                p.east, p.north = p._map_e + anchor[0], p._map_n + anchor[1]
                p.sigma_m = math.sqrt(1.0 / p._weight + a2)

    # ------------------------------------------------------------ smoothing
    def refine(self) -> int:
        """Re-solve every frame's offset and every entry's position at once from all the
        views merged so far; returns the entries folded into others as duplicates.

        The online merge is a forward filter: a frame's offset is fixed from the map as it
        was, so small registration errors random-walk along the chain and the map's
        anchoring is the mean of those offsets. Here the views keep their entries, and
        the offsets ``o_f`` and positions ``p_j`` solve one linear least-squares problem
        per axis: each view ``x = p_j + o_f`` (its own variance, Huber-weighted past
        ``REFINE_ROBUST`` sigmas), the offsets a zero-mean Gauss-Markov sequence (the
        GPS bias, plus ``REFINE_WHITE_M`` of white pose error). Every frame then informs
        every other (a smoother, not a filter), and the map is anchored where the solved
        offsets average to zero: the flight-mean pose error (or on the ground control
        markers, when some were seen). Entries that end within ``DUPLICATE_M`` of each
        other and never share a frame are one plant seen on two passes: folded together
        and solved again. Called once the scout has flown (``FrameMapper.finish``).
        """
        if not self._frame_times:
            return 0
        late = self._late_views
        frame = np.concatenate(self._view_frame + [np.array([v[0] for v in late], int)])
        pts = np.concatenate(self._view_pts + [np.array([v[1] for v in late]).reshape(-1, 2)])
        var = np.concatenate(self._view_var + [np.array([v[2] for v in late], float)])
        views = np.concatenate(self._view_entry + [np.array([v[3] for v in late], int)])
        folded = 0
        while True:
            entry = np.array([self._survivor(i) for i in views])
            ids, col = np.unique(entry, return_inverse=True)
            offsets, where = self._smooth(frame, pts, var, col, len(ids))
            # the gauge: the frames' offsets average to zero, so the map sits at the
            # flight-mean pose error, the floor. The Gauss-Markov prior alone fixes it
            # with the first and last frames weighted ~1 / (1 - a) (20x) an inner one's,
            # and the filter errs most just there (the climb in, the turn for home): on
            # held-out fields that put the map 1.2-1.3x the mean pose error off
            gauge = offsets.mean(axis=0)
            offsets, where = offsets - gauge, where + gauge
            for k, i in enumerate(ids):
                plant = self.plants[i]
                plant._map_e, plant._map_n = where[k] - self._anchor
                plant.east, plant.north = where[k]
            merged = self._fold_duplicates(ids, where, frame, col)
            folded += merged
            if not merged:
                break
        if self._gcp_views:
            self._register_to_gcps(offsets, ids, where)
        self._buckets = {}
        for plant in self.plants:
            if plant.merged_into is None:
                self._buckets.setdefault(self._key(plant._map_e, plant._map_n), []).append(plant)
        self.version += 1
        return folded

    def _register_to_gcps(self, offsets: np.ndarray, ids: np.ndarray, where: np.ndarray) -> None:
        """The refined map moved onto the markers: each marker's refined map position (its
        sightings less their frames' solved offsets, averaged) against its surveyed one,
        the transform fitted (``fit_registration``) and applied to every entry."""
        seen: dict[int, list[np.ndarray]] = {}
        for frame, marker, x, _ in self._gcp_views:
            seen.setdefault(marker, []).append(x - offsets[frame])
        markers = sorted(seen)
        mapped = np.array([np.mean(seen[m], axis=0) for m in markers])
        self.registration = fit_registration(mapped, np.array([self.gcps[m] for m in markers]))
        moved = self.registration.apply(where)
        for k, i in enumerate(ids):
            plant = self.plants[i]
            plant.east, plant.north = moved[k]
            plant._map_e, plant._map_n = moved[k] - self._anchor

    def _survivor(self, i: int) -> int:
        while self.plants[i].merged_into is not None:
            i = self.plants[i].merged_into
        return i

    def _smooth(self, frame, pts, var, col, n_entries) -> tuple[np.ndarray, np.ndarray]:
        """(frames, 2) offsets and (entries, 2) positions: the least-squares solution.

        Unknowns per axis: each frame's offset ``o_f``, the bias under it ``b_f`` and each
        entry ``p_j``; ``o_f - b_f`` is white (``REFINE_WHITE_M``), ``b`` the stationary
        Gauss-Markov sequence (``b_0`` with the bias's variance, ``b_f - a b_(f-1)`` with
        ``(1 - a^2)`` of it).
        """
        n_frames = len(self._frame_times)
        n = 2 * n_frames + n_entries  # [o..., b..., p...]
        a = np.exp(-np.diff(np.asarray(self._frame_times)) / self.bias_tau_s)
        s2, w2 = self.bias_sigma_m**2, REFINE_WHITE_M**2
        q = np.maximum((1.0 - a * a) * s2, 1e-12)
        o = np.arange(n_frames)
        b = n_frames + o
        k = b[1:]
        prior = sparse.coo_matrix(
            (np.concatenate([np.full(n_frames, 1.0 / w2), np.full(n_frames, 1.0 / w2),
                             np.full(n_frames, -1.0 / w2), np.full(n_frames, -1.0 / w2),
                             [1.0 / max(s2, 1e-12)], 1.0 / q, a * a / q, -a / q, -a / q]),
             (np.concatenate([o, b, o, b, [b[0]], k, k - 1, k, k - 1]),
              np.concatenate([o, b, b, o, [b[0]], k, k - 1, k - 1, k]))),
            shape=(n, n),
        )
        f, p = frame, 2 * n_frames + col
        weight = 1.0 / var
        for _ in range(REFINE_ITERATIONS):
            views = sparse.coo_matrix(
                (np.tile(weight, 4), (np.concatenate([f, p, f, p]), np.concatenate([f, p, p, f]))),
                shape=(n, n),
            )
            rhs = np.zeros((n, 2))
            np.add.at(rhs, f, weight[:, None] * pts)
            np.add.at(rhs, p, weight[:, None] * pts)
            x = spsolve((prior + views).tocsc(), rhs)
            sigmas = np.linalg.norm(pts - x[f] - x[p], axis=1) / np.sqrt(var)
            weight = np.minimum(1.0, REFINE_ROBUST / np.maximum(sigmas, 1e-9)) / var
        return x[:n_frames], x[2 * n_frames:]

    def _fold_duplicates(self, ids, where, frame, col) -> int:
        """Fold entries within ``DUPLICATE_M`` that never share a frame; returns how many."""
        frames_of = [set() for _ in ids]
        for c, f in zip(col.tolist(), frame.tolist(), strict=True):
            frames_of[c].add(f)
        folded = 0
        gone: set[int] = set()
        for i, j in sorted(cKDTree(where).query_pairs(self.duplicate_m)):
            if i in gone or j in gone or frames_of[i] & frames_of[j]:
                continue
            first_wins = self.plants[ids[i]].views >= self.plants[ids[j]].views
            keep, drop = (i, j) if first_wins else (j, i)
            self._fold(self.plants[ids[keep]], self.plants[ids[drop]])
            frames_of[keep] |= frames_of[drop]
            gone.add(drop)
            folded += 1
        return folded

    def _fold(self, keep: MappedPlant, drop: MappedPlant) -> None:
        drop.merged_into = keep.id
        keep.votes = keep.votes + drop.votes
        keep.class_id = int(np.argmax(keep.votes))
        keep._weight += drop._weight
        keep.confidence = max(keep.confidence, drop.confidence)
        keep.views += drop.views
        keep.first_seen_s = min(keep.first_seen_s, drop.first_seen_s)
        keep.last_seen_s = max(keep.last_seen_s, drop.last_seen_s)
        keep.sigma_m = math.sqrt(1.0 / keep._weight + self._anchor_var())
        self._confirm(keep)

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

    def entries(self) -> list[MappedPlant]:
        """The mapped plants, less the duplicates ``refine`` folded into others."""
        return [p for p in self.plants if p.merged_into is None]

    def __len__(self) -> int:
        return len(self.entries())

    def positions(self, positive_only: bool = False) -> np.ndarray:
        """(n, 2) ENU east, north of the mapped plants (only positives if asked)."""
        plants = self.positives() if positive_only else self.entries()
        return np.array([(p.east, p.north) for p in plants], dtype=float).reshape(-1, 2)
