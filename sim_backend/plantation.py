"""Procedural coffee plantation: rows, jitter, Table I growth stages, neighbour contagion.

The paper's generator (Sec. III-A, Table I) rebuilt in numpy. Every plantation is drawn
from a ``numpy.random.Generator`` so a seed reproduces it exactly. Positions are in the
**field frame** (``u`` across the rows, ``v`` along them, metres from the origin corner);
``Plantation.in_enu(heading_deg)`` rotates them into ENU for a field whose rows are not
north-south.

Layout: rows run along ``v``, ``ROW_SPACING_M`` = 3.5 m apart in ``u``; plants stand
``PLANT_SPACING_M`` = 1.5 m apart along a row; each position gets independent Gaussian
jitter of ``JITTER_SIGMA_M`` = 0.15 m per axis. Rows and plants are centred in the field,
so the default 30 x 50 plantation fills a 105 m x 75 m field with half a spacing of margin.

Stages are drawn independently from Table I; then, once, each *initially* diseased plant
infects each of its adjacent plants (the two row neighbours along the row and the two
inter-row neighbours at the same position in the next rows) with p = 0.25. A plant
already positive (diseased or dead) stays as it is; contagion does not chain.

Plant size by stage (our numbers: Coffea arabica under field management, the paper gives
none): the table ``STAGE_SIZE_M`` holds (height, canopy radius) in metres, and every plant
is scaled by an independent factor ``1 + 0.08 * N(0, 1)`` clipped to [0.8, 1.2] so the
canopy is not a uniform carpet.

Field-specific disease (fields whose foci recur): ``generate_plantation(..., foci=[(u, v,
radius_m), ...])`` multiplies the diseased and dead probabilities by a factor that falls
from ``focus_factor`` at a focus centre to ``background_factor`` far away (Gaussian in the
distance with sigma = radius); every draw is still fresh each episode, so only *where*
disease concentrates recurs, not which plants are sick.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "STAGES",
    "STAGE_PROBABILITIES",
    "STAGE_SIZE_M",
    "DISEASED",
    "DEAD",
    "ROW_SPACING_M",
    "PLANT_SPACING_M",
    "JITTER_SIGMA_M",
    "CONTAGION_P",
    "Plantation",
    "PlantMapError",
    "generate_plantation",
    "from_geojson",
]

STAGES = ("seedling", "young", "mature", "flowering", "fruiting", "diseased", "dead")
STAGE_PROBABILITIES = np.array([0.05, 0.15, 0.40, 0.15, 0.12, 0.08, 0.05])  # Table I
DISEASED = STAGES.index("diseased")
DEAD = STAGES.index("dead")
HEALTHY_CODES = np.arange(DISEASED)  # seedling .. fruiting

# (height m, canopy radius m) per stage code
STAGE_SIZE_M = np.array(
    [
        [0.30, 0.15],  # seedling
        [0.80, 0.35],  # young
        [1.80, 0.70],  # mature
        [1.80, 0.70],  # flowering
        [1.90, 0.75],  # fruiting
        [1.50, 0.55],  # diseased: defoliating (leaf rust), shorter and thinner
        [1.10, 0.35],  # dead: leafless frame
    ]
)
SIZE_JITTER = 0.08

ROW_SPACING_M = 3.5
PLANT_SPACING_M = 1.5
JITTER_SIGMA_M = 0.15
CONTAGION_P = 0.25

# a surveyed plant's contagion neighbours lie within this range (row neighbour 1.5 m,
# inter-row 3.5 m); see _map_pairs
MAP_ADJACENCY_M = 4.0


class PlantMapError(ValueError):
    """A plant map (GeoJSON) is unreadable or malformed; ``str(err)`` is one line."""


@dataclass(eq=False)
class Plantation:
    """Plants as parallel arrays; one index per plant.

    Attributes
    ----------
    x_m, y_m : (n,) float64
        Field-frame ``u`` (across rows) and ``v`` (along rows), metres; after
        :meth:`in_enu`, east and north.
    stage : (n,) int8
        Stage code, an index into :data:`STAGES`.
    height_m, canopy_radius_m : (n,) float64
        Plant height above ground and canopy radius, metres.
    row_index, plant_index : (n,) int32
        Row number (0 = first along ``u``) and position along the row; -1 for plants
        seeded from a map without a grid.
    width_m, length_m : float
        Field extent across and along the rows, metres.
    row_spacing_m, plant_spacing_m : float
        The planting geometry: rows this far apart, plants this far apart along a row.
    """

    x_m: np.ndarray
    y_m: np.ndarray
    stage: np.ndarray
    height_m: np.ndarray
    canopy_radius_m: np.ndarray
    row_index: np.ndarray
    plant_index: np.ndarray
    width_m: float
    length_m: float
    row_spacing_m: float = ROW_SPACING_M
    plant_spacing_m: float = PLANT_SPACING_M
    _tree: cKDTree | None = field(default=None, init=False, repr=False)

    def __len__(self) -> int:
        return int(self.x_m.shape[0])

    @property
    def positive(self) -> np.ndarray:
        """(n,) bool: diseased or dead, the plants the scout must find."""
        return self.stage >= DISEASED

    @property
    def tree(self) -> cKDTree:
        """2-D k-d tree over (x, y), built on first use."""
        if self._tree is None:
            self._tree = cKDTree(np.column_stack([self.x_m, self.y_m]))
        return self._tree

    def query_radius(self, x: float, y: float, r: float) -> np.ndarray:
        """Indices of plants within horizontal distance ``r`` (m) of ``(x, y)`` (m), sorted."""
        idx = self.tree.query_ball_point((x, y), r)
        return np.sort(np.asarray(idx, dtype=np.intp))

    def subset(self, indices: np.ndarray) -> Plantation:
        """The plants at ``indices`` (same field extent), e.g. those near a camera."""
        return Plantation(
            self.x_m[indices],
            self.y_m[indices],
            self.stage[indices],
            self.height_m[indices],
            self.canopy_radius_m[indices],
            self.row_index[indices],
            self.plant_index[indices],
            self.width_m,
            self.length_m,
            self.row_spacing_m,
            self.plant_spacing_m,
        )

    def in_enu(self, heading_deg: float) -> Plantation:
        """The same plants with (x, y) rotated from the field frame into ENU.

        ``heading_deg`` is the compass bearing of the rows (the ``v`` axis), degrees;
        ``east = u cos h + v sin h``, ``north = -u sin h + v cos h``. Identity at 0.
        """
        if heading_deg % 360.0 == 0.0:
            return self
        h = np.radians(heading_deg)
        east = self.x_m * np.cos(h) + self.y_m * np.sin(h)
        north = -self.x_m * np.sin(h) + self.y_m * np.cos(h)
        out = self.subset(np.arange(len(self)))
        out.x_m, out.y_m = east, north
        return out


def _rng(rng_or_seed: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def _sizes(stage: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    scale = np.clip(1.0 + SIZE_JITTER * rng.standard_normal(stage.shape[0]), 0.8, 1.2)
    return STAGE_SIZE_M[stage, 0] * scale, STAGE_SIZE_M[stage, 1] * scale


def _spread_contagion(
    stage: np.ndarray, pairs: np.ndarray, p: float, rng: np.random.Generator
) -> np.ndarray:
    """Each initially diseased plant infects each adjacent healthy plant with prob. ``p``.

    ``pairs`` is (m, 2) undirected adjacency. One draw per (diseased source, target)
    edge, so a plant with two diseased neighbours faces two independent 0.25 chances.
    """
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])
    dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
    live = (stage[src] == DISEASED) & (stage[dst] < DISEASED)
    hit = live & (rng.random(src.shape[0]) < p)
    out = stage.copy()
    out[dst[hit]] = DISEASED
    return out


def _grid_pairs(rows: int, plants_per_row: int) -> np.ndarray:
    """Adjacent (row, inter-row) pairs of a rows x plants_per_row grid, flat ids r*P + j."""
    ids = np.arange(rows * plants_per_row).reshape(rows, plants_per_row)
    along = np.column_stack([ids[:, :-1].ravel(), ids[:, 1:].ravel()])
    across = np.column_stack([ids[:-1, :].ravel(), ids[1:, :].ravel()])
    return np.concatenate([along, across]).astype(np.intp)


def _stage_probabilities(
    u: np.ndarray,
    v: np.ndarray,
    foci: Sequence[tuple[float, float, float]],
    focus_factor: float,
    background_factor: float,
) -> np.ndarray:
    """(n, 7) per-plant stage probabilities: Table I, positives reweighted near foci."""
    w = np.zeros(u.shape[0])
    for fu, fv, radius in foci:
        if radius <= 0:
            raise ValueError(f"focus radius must be > 0 m, got {radius}")
        d2 = (u - fu) ** 2 + (v - fv) ** 2
        w = np.maximum(w, np.exp(-0.5 * d2 / radius**2))
    factor = background_factor + (focus_factor - background_factor) * w
    probs = np.tile(STAGE_PROBABILITIES, (u.shape[0], 1))
    probs[:, DISEASED:] *= factor[:, None]
    pos = probs[:, DISEASED:].sum(axis=1)
    if np.any(pos >= 1.0):
        raise ValueError("focus_factor makes the positive probability reach 1; lower it")
    healthy = STAGE_PROBABILITIES[:DISEASED]
    probs[:, :DISEASED] = healthy[None, :] / healthy.sum() * (1.0 - pos)[:, None]
    return probs


def _draw_stages(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One categorical draw per row of ``probs`` (inverse CDF, vectorised)."""
    cdf = np.cumsum(probs, axis=1)
    cdf[:, -1] = 1.0
    draw = rng.random(probs.shape[0])
    return (draw[:, None] > cdf).sum(axis=1).astype(np.int8)


def generate_plantation(
    rng_or_seed: np.random.Generator | int | None = None,
    rows: int = 30,
    plants_per_row: int = 50,
    width_m: float | None = None,
    length_m: float | None = None,
    *,
    foci: Sequence[tuple[float, float, float]] = (),
    focus_factor: float = 4.0,
    background_factor: float = 0.25,
    contagion_p: float = CONTAGION_P,
    row_spacing_m: float = ROW_SPACING_M,
    plant_spacing_m: float = PLANT_SPACING_M,
) -> Plantation:
    """Draw one plantation.

    Parameters
    ----------
    rng_or_seed : numpy Generator, int or None
        Source of all randomness (a seed builds ``default_rng(seed)``).
    rows, plants_per_row : int
        Grid size when the field size is not given (the paper's 30 x 50).
    width_m, length_m : float, optional
        Field extent across / along the rows, metres. When given, ``rows`` =
        ``floor(width_m / 3.5)`` and ``plants_per_row`` = ``floor(length_m / 1.5)``
        (at least 1), centred in the field. Otherwise the field is
        ``rows * 3.5`` x ``plants_per_row * 1.5`` m.
    foci : sequence of (u_m, v_m, radius_m)
        Fixed disease foci in the field frame (metres); empty = Table I everywhere.
    focus_factor, background_factor : float
        Multipliers of the diseased and dead probabilities at a focus centre and far
        from every focus (only used when ``foci`` is not empty).
    contagion_p : float
        Probability that an initially diseased plant infects each adjacent plant.
    row_spacing_m, plant_spacing_m : float
        The planting geometry (today's 3.5 m x 1.5 m; dense Brazilian blocks 2.5 x 0.7 m).

    Returns
    -------
    Plantation
    """
    rng = _rng(rng_or_seed)
    if not (row_spacing_m > 0 and plant_spacing_m > 0):
        raise ValueError(f"spacings must be > 0, got {row_spacing_m} x {plant_spacing_m}")
    if width_m is not None:
        if width_m <= 0:
            raise ValueError(f"width_m must be > 0, got {width_m}")
        rows = max(1, int(width_m // row_spacing_m))
    if length_m is not None:
        if length_m <= 0:
            raise ValueError(f"length_m must be > 0, got {length_m}")
        plants_per_row = max(1, int(length_m // plant_spacing_m))
    if rows < 1 or plants_per_row < 1:
        raise ValueError(f"need at least one row and one plant, got {rows} x {plants_per_row}")
    width = float(width_m) if width_m is not None else rows * row_spacing_m
    length = float(length_m) if length_m is not None else plants_per_row * plant_spacing_m

    row_idx, plant_idx = np.divmod(np.arange(rows * plants_per_row), plants_per_row)
    u0 = (width - (rows - 1) * row_spacing_m) / 2.0
    v0 = (length - (plants_per_row - 1) * plant_spacing_m) / 2.0
    n = rows * plants_per_row
    u = u0 + row_idx * row_spacing_m + JITTER_SIGMA_M * rng.standard_normal(n)
    v = v0 + plant_idx * plant_spacing_m + JITTER_SIGMA_M * rng.standard_normal(n)

    if foci:
        stage = _draw_stages(
            _stage_probabilities(u, v, foci, focus_factor, background_factor), rng
        )
    else:
        stage = rng.choice(len(STAGES), size=n, p=STAGE_PROBABILITIES).astype(np.int8)
    stage = _spread_contagion(stage, _grid_pairs(rows, plants_per_row), contagion_p, rng)
    height, canopy = _sizes(stage, rng)
    return Plantation(
        u, v, stage, height, canopy,
        row_idx.astype(np.int32), plant_idx.astype(np.int32), width, length,
        float(row_spacing_m), float(plant_spacing_m),
    )


# --- plant maps -------------------------------------------------------------------------

# statuses a map may give beside the stage names; "healthy" draws a healthy stage
MAP_STATUS_ALIASES = {"healthy": -1, "sick": DISEASED, "infected": DISEASED}


def _read_points(path: Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlantMapError(f"plant map {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise PlantMapError(f"plant map {path}: cannot read ({err})") from None
    except json.JSONDecodeError as err:
        raise PlantMapError(f"plant map {path}: not JSON (line {err.lineno}: {err.msg})") from None
    except RecursionError:
        raise PlantMapError(f"plant map {path}: not JSON (nested too deeply)") from None
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise PlantMapError(f"plant map {path}: expected a GeoJSON FeatureCollection")
    features = doc.get("features")
    if not isinstance(features, list) or not features:
        raise PlantMapError(f"plant map {path}: 'features' must be a non-empty list")
    lons, lats, statuses = [], [], []
    for i, feat in enumerate(features):
        geom = feat.get("geometry") if isinstance(feat, dict) else None
        if not isinstance(geom, dict) or geom.get("type") != "Point":
            raise PlantMapError(f"plant map {path}: features[{i}].geometry must be a Point")
        coords = geom.get("coordinates")
        if (
            not isinstance(coords, list)
            or len(coords) < 2
            or not all(isinstance(c, (int, float)) and np.isfinite(c) for c in coords[:2])
        ):
            raise PlantMapError(
                f"plant map {path}: features[{i}].geometry.coordinates must be [lon, lat]"
            )
        props = feat.get("properties") or {}
        status = props.get("status") if isinstance(props, dict) else None
        if not isinstance(status, str):
            raise PlantMapError(f"plant map {path}: features[{i}].properties.status is missing")
        status = status.strip().lower()
        if status not in STAGES and status not in MAP_STATUS_ALIASES:
            allowed = ", ".join((*MAP_STATUS_ALIASES, *STAGES))
            raise PlantMapError(
                f"plant map {path}: features[{i}].properties.status {status!r} "
                f"is not one of {allowed}"
            )
        lons.append(float(coords[0]))
        lats.append(float(coords[1]))
        statuses.append(status)
    return np.array(lats), np.array(lons), statuses


def _map_pairs(u: np.ndarray, v: np.ndarray, tree: cKDTree) -> np.ndarray:
    """Adjacency of surveyed plants: each plant's nearest plant on each of its four sides.

    A side is the 90-degree sector around +u, -u, +v or -v (field frame); only plants
    within ``MAP_ADJACENCY_M`` count. On a regular grid this is exactly the two row
    neighbours and the two inter-row neighbours (the second plant along the row, 3.0 m
    away, lies in the same sector as the first and loses to it).
    """
    pairs = tree.query_pairs(MAP_ADJACENCY_M, output_type="ndarray")
    if pairs.shape[0] == 0:
        return pairs.reshape(0, 2).astype(np.intp)
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])
    dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
    du, dv = u[dst] - u[src], v[dst] - v[src]
    sector = np.where(np.abs(du) > np.abs(dv), np.where(du > 0, 0, 1), np.where(dv > 0, 2, 3))
    order = np.lexsort((np.hypot(du, dv), sector, src))
    key = src[order] * 4 + sector[order]
    first = order[np.concatenate([[True], key[1:] != key[:-1]])]
    return np.unique(np.sort(np.column_stack([src[first], dst[first]]), axis=1), axis=0)


def from_geojson(
    path: str | Path,
    origin_lat: float,
    origin_lon: float,
    heading_deg: float = 0.0,
    width_m: float | None = None,
    length_m: float | None = None,
    rng_or_seed: np.random.Generator | int | None = None,
    *,
    contagion_p: float = CONTAGION_P,
    row_spacing_m: float = ROW_SPACING_M,
    plant_spacing_m: float = PLANT_SPACING_M,
) -> Plantation:
    """A plantation seeded from a surveyed plant map.

    Each GeoJSON Point feature is one plant at ``[lon, lat]`` (degrees, WGS84) with
    ``properties.status`` a stage name or ``healthy`` (a healthy stage is drawn from
    Table I's healthy proportions each call). Mapped diseased plants then spread
    contagion to their adjacent plants (nearest on each side, within 4 m) with fresh
    randomness each call, so training sees the field's known foci and plausible growth.

    Parameters
    ----------
    path : str or Path
        GeoJSON FeatureCollection.
    origin_lat, origin_lon : float
        Field origin corner, degrees.
    heading_deg : float
        Compass bearing of the rows (field ``v`` axis), degrees.
    width_m, length_m : float, optional
        Field extent, metres; when given, every plant must fall inside it. Default:
        the plants' extent plus half a row spacing.
    rng_or_seed : numpy Generator, int or None
        Randomness for healthy stages, contagion and plant sizes.

    Raises
    ------
    PlantMapError
        The file is missing, not GeoJSON, a feature is malformed or a plant lies
        outside the field.
    """
    import pymap3d

    path = Path(path)
    rng = _rng(rng_or_seed)
    lats, lons, statuses = _read_points(path)
    east, north, _ = pymap3d.geodetic2enu(lats, lons, 0.0, origin_lat, origin_lon, 0.0)
    h = np.radians(heading_deg)
    u = east * np.cos(h) - north * np.sin(h)  # inverse of east = u cos h + v sin h
    v = east * np.sin(h) + north * np.cos(h)
    width = float(width_m) if width_m is not None else float(u.max()) + ROW_SPACING_M / 2
    length = float(length_m) if length_m is not None else float(v.max()) + PLANT_SPACING_M / 2
    outside = (u < 0) | (v < 0) | (u > width) | (v > length)
    if np.any(outside):
        i = int(np.flatnonzero(outside)[0])
        raise PlantMapError(
            f"plant map {path}: features[{i}] lies outside the field "
            f"(u={u[i]:.1f} m, v={v[i]:.1f} m, field {width:.1f} x {length:.1f} m); "
            f"{int(outside.sum())} plant(s) outside"
        )
    codes = np.array(
        [STAGES.index(s) if s in STAGES else MAP_STATUS_ALIASES[s] for s in statuses],
        dtype=np.int8,
    )
    unknown = codes < 0
    healthy_p = STAGE_PROBABILITIES[:DISEASED] / STAGE_PROBABILITIES[:DISEASED].sum()
    codes[unknown] = rng.choice(HEALTHY_CODES, size=int(unknown.sum()), p=healthy_p)
    tree = cKDTree(np.column_stack([u, v]))
    codes = _spread_contagion(codes, _map_pairs(u, v, tree), contagion_p, rng)
    height, canopy = _sizes(codes, rng)
    minus = np.full(len(u), -1, dtype=np.int32)
    out = Plantation(u, v, codes, height, canopy, minus, minus.copy(), width, length)
    out._tree = tree
    return out
