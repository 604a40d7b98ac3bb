"""Camera images of the simulated plantation, drawn with OpenCV on uint8.

What the camera sees, far to near (painter's order):

* sky above the horizon (oblique views), a vertical gradient;
* the ground: a pre-made, tileable texture of the field (red latosol soil with noise,
  mulch under the rows, grass strips between them, rows 3.5 m apart) mapped onto
  the ground plane z = 0 through its homography (``cv2.warpPerspective``), hazed
  with distance;
* plant shadows, cast away from a sun whose direction changes per frame;
* plants, each drawn as the projection of its canopy volume: a vertical cylinder of
  the plant's canopy radius from the ground to its height, the same volume
  ``aqr_field.field.camera`` boxes, so the labels fit what is drawn. The silhouette is the
  convex hull of the projected volume (clipped at the near plane), filled in a
  shaded base colour, with leaf clusters lit by the sun inside it. Colours by stage:
  healthy stages green (flowering with white blossom, fruiting with red cherries),
  diseased yellowed with rust-orange and brown spots, dead grey-brown, sparse twigs.

Then per-frame light and colour jitter (white balance, exposure, gamma) and sensor
noise. Sizes come from the plant arrays (the generator sizes plants by stage).

``look`` (``sim_backend.looks.FieldLook``) changes what a real field and camera vary:
the ground tile (its own seed, colours, weeds, bare gaps, large shadows; cached per
field), the foliage tint, lobed canopy outlines (``_silhouette``), the diseased plants'
look (rust spots on green, chlorosis, defoliation), and the camera's colour profile and
optics (``frame_effects``). Without one the frame is the simulator's field as before.
Plants are drawn one by one by ``_draw_plant`` in painter's order, so other things on
the ground (markers) can be drawn by functions of their own in the same pass.
``background="plain"`` draws plants alone on a flat grey, for tests that compare the
drawn pixels with the label boxes.

Frames: world ENU metres (x east, y north, z up); camera: OpenCV (x right, y down,
z forward), ``x_cam = R @ x_world + t``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtri

from sim_backend.looks import DEFAULT_LOOK, DISEASE_LOOKS, FieldLook, frame_effects
from sim_backend.markers import draw_markers

__all__ = ["render", "visible_fractions", "NEAR_M", "CANOPY_RING", "canopy_volume_points"]

NEAR_M = 0.01  # near clipping plane, metres in front of the lens (as aqr_field.field.camera)
CANOPY_RING = 24  # samples around the cylinder's top and bottom circles

_ROW_SPACING_M = 3.5
_TEX_M_PER_PX = 0.01
_TEX_SIZE = (700, 600)  # (width across rows = 2 row spacings, length along rows), pixels
_SHIFT = 4  # sub-pixel bits for cv2 polygon drawing
_SCALE = 1 << _SHIFT
_PLAIN_GREY = (128, 128, 128)
_TINY_PX = 6  # plants smaller than this on screen are drawn as a flat silhouette
# The ground (texture, sky, haze, shadows) is drawn at no more than this many pixels and
# scaled up: its texture (1 cm a pixel) is coarser than a 1080p pixel at capture height
# (2.4 mm at 4 m), so half-resolution ground loses nothing there, at a quarter of the
# cost of the warp that dominates a frame. Plants are always drawn at full resolution.
_GROUND_MAX_PX = 1_100_000
_LEAF_SIDES = 12  # polygon sides of a leaf ellipse (a few pixels to a few tens wide)
_DOT_SIDES = 8
_COLOUR_STEP = 6.0  # leaf colours are grouped to this many levels per channel
_GRAIN_PAD = 32  # the cached sensor grain is this much larger; each frame takes a window

# base BGR colours per stage code (seedling .. dead), before lighting
_STAGE_BASE = np.array(
    [
        (60, 170, 110),  # seedling: light green
        (50, 145, 70),  # young
        (35, 110, 40),  # mature: dark glossy green
        (35, 110, 40),  # flowering
        (35, 105, 45),  # fruiting
        (40, 150, 160),  # diseased: yellowed
        (95, 105, 115),  # dead: grey-brown
    ],
    dtype=np.float64,
)
_BLOSSOM = (235, 245, 245)
_CHERRY = (40, 40, 190)
_RUST = (20, 110, 220)
_LESION = (30, 55, 95)
_TWIG = (55, 70, 90)


def canopy_volume_points(x: float, y: float, height: float, radius: float, n: int = CANOPY_RING):
    """(2n, 3) ENU points on the top and bottom circles of a plant's canopy cylinder, metres.

    Their convex hull is the cylinder up to the sampling (the polygon is inscribed; at
    n = 24 its radius is within 0.9 % of the circle's).
    """
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.column_stack([x + radius * np.cos(a), y + radius * np.sin(a)])
    bottom = np.column_stack([ring, np.zeros(n)])
    top = np.column_stack([ring, np.full(n, height)])
    return np.vstack([bottom, top])


def _periodic_noise(shape: tuple[int, int], sigma_px: tuple[float, float], rng) -> np.ndarray:
    """Tileable smooth noise (Gaussian-filtered white noise, filtered in Fourier space), ~N(0,1)."""
    h, w = shape
    white = rng.standard_normal((h, w))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    sy, sx = sigma_px
    gain = np.exp(-2.0 * np.pi**2 * ((fx * sx) ** 2 + (fy * sy) ** 2))
    out = np.fft.irfft2(np.fft.rfft2(white) * gain, s=(h, w))
    return out / (out.std() + 1e-12)


@functools.lru_cache(maxsize=8)
def _field_texture(key: tuple = DEFAULT_LOOK.ground_key) -> np.ndarray:
    """The ground tile of a field (``FieldLook.ground_key``): columns along u (across
    rows), rows along v; rows at u = 0 and 3.5 m. Made once per field (cached)."""
    seed, soil, mulch, grass, grass_edge, weeds, gaps, shadows = key
    rng = np.random.default_rng(seed)
    w, h = _TEX_SIZE
    u = (np.arange(w) * _TEX_M_PER_PX)[None, :]
    fine = _periodic_noise((h, w), (1.5, 1.5), rng)
    mid = _periodic_noise((h, w), (12.0, 12.0), rng)
    coarse = _periodic_noise((h, w), (60.0, 60.0), rng)
    streak = _periodic_noise((h, w), (25.0, 1.5), rng)  # grass blades along the rows
    clods = _periodic_noise((h, w), (4.0, 4.0), rng)

    soil, mulch, grass = (np.array(c, float) for c in (soil, mulch, grass))
    # distance (m) across the rows to the nearest row line, with a wavy edge
    d_row = np.abs(((u + _ROW_SPACING_M / 2) % _ROW_SPACING_M) - _ROW_SPACING_M / 2)
    d_row = d_row + 0.12 * mid
    w_grass = np.clip((d_row - grass_edge) / 0.25, 0.0, 1.0) * np.clip(0.75 + 0.35 * coarse, 0, 1)
    w_mulch = np.clip((0.75 - d_row) / 0.3, 0.0, 1.0) * np.clip(0.5 + 0.5 * clods, 0, 1)
    if gaps > 0:  # bare patches in the cover crop
        patches = _periodic_noise((h, w), (30.0, 30.0), rng)
        w_grass = w_grass * np.clip((patches - _quantile(gaps)) / 0.3 + 0.5, 0.0, 1.0)
    base = soil[None, None, :] * (1.0 + 0.10 * coarse + 0.08 * mid)[..., None]
    base = base * (1 - w_mulch[..., None]) + mulch * w_mulch[..., None]
    grass_px = grass[None, None, :] * (1.0 + 0.18 * streak + 0.08 * coarse)[..., None]
    base = base * (1 - w_grass[..., None]) + grass_px * w_grass[..., None]
    if weeds > 0:  # weed patches on the soil strips: the cover crop's green, leafier
        patches = _periodic_noise((h, w), (8.0, 8.0), rng)
        w_weed = np.clip((patches - _quantile(weeds)) / 0.4, 0.0, 1.0) * (1 - w_grass)
        weed_px = grass[None, None, :] * (0.8 + 0.25 * clods)[..., None]
        base = base * (1 - w_weed[..., None]) + weed_px * w_weed[..., None]
    if shadows > 0:  # soft large shadows (shade trees, clouds) cut by the tile
        dark = np.clip(_periodic_noise((h, w), (90.0, 90.0), rng) - 0.5, 0.0, 1.5) / 1.5
        base = base * (1.0 - shadows * dark)[..., None]
    base = base * (1.0 + 0.07 * fine)[..., None]
    return np.clip(base, 0, 255).astype(np.uint8)


def _quantile(share: float) -> float:
    """The N(0, 1) level a share ``share`` of the noise lies above (patch cover)."""
    return float(ndtri(1.0 - share))


def _row_phase(plants, heading_deg: float) -> float:
    """Offset (m) of the row lines across the rows, from the plants' positions (circular mean)."""
    x = np.asarray(getattr(plants, "x_m", ()), dtype=float)
    if x.size == 0:
        return 0.0
    h = np.radians(heading_deg)
    u = x * np.cos(h) - np.asarray(plants.y_m, dtype=float) * np.sin(h)
    ang = 2.0 * np.pi * u / _ROW_SPACING_M
    return float(np.arctan2(np.sin(ang).mean(), np.cos(ang).mean()) / (2 * np.pi) * _ROW_SPACING_M)


def _draw_ground(img, K, R, t, heading_deg, u_phase, haze_colour,
                 look: FieldLook = DEFAULT_LOOK) -> None:
    """Texture onto the ground plane, sky above the horizon, distance haze."""
    height, width = img.shape[:2]
    tex = _field_texture(look.ground_key)
    h = np.radians(heading_deg)
    c, s = np.cos(h), np.sin(h)
    m = _TEX_M_PER_PX
    # texture pixel (a, b) -> field (u, v) = (a m + u_phase, b m) -> ENU (x, y)
    tex_to_world = np.array(
        [[m * c, m * s, u_phase * c], [-m * s, m * c, -u_phase * s], [0.0, 0.0, 1.0]]
    )
    ground_to_img = K @ np.column_stack([R[:, 0], R[:, 1], t])
    H = ground_to_img @ tex_to_world
    cv2.warpPerspective(
        tex, H, (width, height), dst=img, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
    )
    # ray through pixel (u, v): d = R^T K^-1 (u, v, 1); its z is linear in (u, v)
    cam_z = float(-(R.T @ t)[2])
    a = (R.T @ np.linalg.inv(K))[2]
    corners = np.array([[0, 0, 1], [width, 0, 1], [0, height, 1], [width, height, 1.0]])
    dz_corners = corners @ a
    if cam_z <= 0:
        img[:] = haze_colour
        return
    far = np.max(np.where(dz_corners < 0, cam_z / np.maximum(-dz_corners, 1e-9), np.inf))
    if far < 25.0:
        return  # near-nadir view: all ground close by, no sky, no haze worth drawing
    # sky and haze vary smoothly: compute them on a coarse grid, then upsample
    step = 8
    cw, ch = -(-width // step), -(-height // step)
    cols = (np.arange(cw, dtype=np.float64) * step)[None, :]
    rows = (np.arange(ch, dtype=np.float64) * step)[:, None]
    dz = a[0] * cols + a[1] * rows + a[2]
    sky_mask = dz >= -1e-4
    depth = cam_z / np.maximum(-dz, 1e-6)  # metres along the optical axis to the ground
    haze = np.where(sky_mask, 1.0, 1.0 - np.exp(-depth / 70.0))
    sky_top = np.array((235.0, 190.0, 140.0))  # BGR: blue overhead
    horizon = np.asarray(haze_colour, float)
    up = np.clip(dz / (np.abs(a[:2]).max() * height * 0.8 + 1e-9), 0.0, 1.0)[..., None]
    fog = np.where(sky_mask[..., None], horizon + (sky_top - horizon) * up, horizon)
    fog = cv2.resize(fog.astype(np.uint8), (width, height), interpolation=cv2.INTER_LINEAR)
    w_fog = cv2.resize(haze.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    img[:] = cv2.blendLinear(fog, img, w_fog, 1.0 - w_fog)


def _project(K, R, t, pts):
    """(n, 3) world points -> (n, 2) pixels and (n,) depth along the optical axis (m)."""
    cam = pts @ R.T + t
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:3], cam[:, 2]


def _clipped_hull(K, R, t, pts) -> np.ndarray | None:
    """Pixel hull of the convex volume spanned by ``pts``, clipped at the near plane."""
    cam = pts @ R.T + t
    front = cam[:, 2] >= NEAR_M
    if not front.any():
        return None
    keep = cam[front]
    if not front.all():
        back = cam[~front]
        # every segment from a point in front to one behind crosses the plane inside the
        # convex volume; together with the front points they span the clipped volume
        f = keep[:, None, :]
        b = back[None, :, :]
        s = (f[..., 2] - NEAR_M) / (f[..., 2] - b[..., 2])
        cross = f + (b - f) * s[..., None]
        keep = np.vstack([keep, cross.reshape(-1, 3)])
    uvw = keep @ K.T
    uv = uvw[:, :2] / uvw[:, 2:3]
    uv = np.clip(uv, -1e5, 1e5)
    return cv2.convexHull((uv * _SCALE).astype(np.int32))


def _visible(K, R, t, plants, width, height) -> np.ndarray:
    """Indices of plants whose bounding sphere meets the view frustum."""
    x = np.asarray(plants.x_m, float)
    y = np.asarray(plants.y_m, float)
    hgt = np.asarray(plants.height_m, float)
    rad = np.asarray(plants.canopy_radius_m, float)
    centre = np.column_stack([x, y, hgt / 2]) @ R.T + t
    rho = np.hypot(rad, hgt / 2)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # side planes of the frustum through the camera centre, inward normals (camera frame)
    normals = np.array(
        [[fx, 0, cx], [-fx, 0, width - cx], [0, fy, cy], [0, -fy, height - cy]], float
    )
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    inside = (centre @ normals.T > -rho[:, None]).all(axis=1)
    inside &= centre[:, 2] + rho > NEAR_M
    return np.flatnonzero(inside)


def _in_view(K, R, t, plants, width, height):
    """Plants meeting the frustum: indices, their ``x, y, height, radius`` and painter's
    order (far to near), as ``render`` draws them and ``visible_fractions`` fills them."""
    idx = _visible(K, R, t, plants, width, height)
    x = np.asarray(plants.x_m, float)[idx]
    y = np.asarray(plants.y_m, float)[idx]
    hgt = np.asarray(plants.height_m, float)[idx]
    rad = np.asarray(plants.canopy_radius_m, float)[idx]
    depth = (np.column_stack([x, y, hgt / 2]) @ R.T + t)[:, 2]
    return idx, x, y, hgt, rad, np.argsort(-depth)


def _hull_roi(hull: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """The pixel rectangle ``(x0, y0, x1, y1)`` a sub-pixel hull covers in the image."""
    bx, by, bw, bh = cv2.boundingRect(hull)
    x0, y0 = max(bx >> _SHIFT, 0), max(by >> _SHIFT, 0)
    x1, y1 = min(((bx + bw) >> _SHIFT) + 2, width), min(((by + bh) >> _SHIFT) + 2, height)
    return None if x1 <= x0 or y1 <= y0 else (x0, y0, x1, y1)


def _plant_rng(x: float, y: float) -> np.random.Generator:
    """Same leaves for the same plant in every frame: seeded by its position (cm)."""
    return np.random.default_rng([int(round(v * 100)) & 0xFFFFFFFF for v in (x, y)])


@dataclass(frozen=True)
class _PlantLook:
    """How one plant is drawn: its base colour, outline, leaf count and disease look."""

    base: np.ndarray  # BGR before lighting
    lobe: np.ndarray | None  # radius share per ring angle (None: the cylinder's circle)
    disease: str  # "rust", "chlorosis", "defoliation" (diseased plants), else ""
    leaf_share: float  # of the leaves a plant of its size has
    spots: float  # share of leaves that are rust or lesion spots (diseased)


_DEFAULT_PLANT = {stage: _PlantLook(_STAGE_BASE[stage], None, "rust" if stage == 5 else "",
                                    1.0, 0.35) for stage in range(len(_STAGE_BASE))}


def _plant_look(x: float, y: float, stage: int, look: FieldLook) -> _PlantLook:
    """The plant's look in a field: the simulator's own with ``DEFAULT_LOOK``; otherwise
    the field's foliage tint, an irregular outline and one of the field's disease looks,
    all seeded by the plant's position (the same plant looks the same in every frame)."""
    if look is DEFAULT_LOOK or not look.effects:
        return _DEFAULT_PLANT[stage]
    prng = np.random.default_rng([int(round(v * 100)) & 0xFFFFFFFF for v in (x, y)] + [7])
    tint = np.asarray(look.foliage) * prng.uniform(0.9, 1.1, 3)
    lobe = None
    if look.lobes > 0:  # a few lobes of random phase: the outline is a bush, not a disc
        a = np.linspace(0.0, 2.0 * np.pi, CANOPY_RING, endpoint=False)
        k = prng.integers(3, 8, 3)
        g = sum(np.cos(kk * a + prng.uniform(0, 2 * np.pi)) for kk in k)
        g = (g - g.min()) / max(np.ptp(g), 1e-9)  # 0 at the deepest notch, 1 at the lobes
        lobe = 1.0 - look.lobes * (1.0 - g)
    base = _STAGE_BASE[stage] * tint
    if stage != 5:
        return _PlantLook(base, lobe, "", 1.0, 0.0)
    disease = DISEASE_LOOKS[int(prng.choice(len(DISEASE_LOOKS), p=look.disease_mix))]
    green, yellow = _STAGE_BASE[2] * tint, _STAGE_BASE[5] * tint
    if disease == "rust":  # green leaves under orange pustules and brown lesions
        u = prng.uniform(0.25, 0.7)
        return _PlantLook(green * (1 - u) + yellow * u, lobe, disease, 1.0,
                          float(prng.uniform(0.2, 0.5)))
    if disease == "chlorosis":  # yellowing, uneven, few spots
        u = prng.uniform(0.6, 1.1)
        return _PlantLook(np.clip(green * (1 - u) + yellow * u, 0, 255), lobe, disease, 1.0,
                          float(prng.uniform(0.0, 0.1)))
    # defoliation: few leaves left, yellow-brown, the ground and twigs show through
    u = prng.uniform(0.3, 0.9)
    return _PlantLook(yellow * (1 - u) + _STAGE_BASE[6] * u, lobe, disease,
                      float(prng.uniform(0.25, 0.5)), float(prng.uniform(0.1, 0.3)))


def _silhouette(K, R, t, x, y, hgt, rad, lobe, origin) -> list[np.ndarray] | None:
    """Sub-pixel polygons (relative to ``origin`` pixels) whose union is the projected
    canopy with a lobed outline: its top and bottom rings and the side faces between them.
    None when part of it is behind the near plane (the caller draws the hull)."""
    a = np.linspace(0.0, 2.0 * np.pi, CANOPY_RING, endpoint=False)
    r = rad * lobe
    ring = np.column_stack([x + r * np.cos(a), y + r * np.sin(a)])
    pts = np.vstack([np.column_stack([ring, np.zeros(CANOPY_RING)]),
                     np.column_stack([ring, np.full(CANOPY_RING, hgt)])])
    uv, depth = _project(K, R, t, pts)
    if (depth < NEAR_M).any():
        return None
    q = ((uv - np.asarray(origin, float)) * _SCALE).astype(np.int32)
    bottom, top = q[:CANOPY_RING], q[CANOPY_RING:]
    nxt = np.roll(np.arange(CANOPY_RING), -1)
    sides = np.stack([bottom, bottom[nxt], top[nxt], top], axis=1)
    return [bottom, top, *sides]


def _fill_union(canvas, polys: list[np.ndarray], colour, line=cv2.LINE_8) -> None:
    """Fill each polygon (one ``fillPoly`` would XOR where they overlap)."""
    for poly in polys:
        cv2.fillPoly(canvas, [poly], colour, line, _SHIFT)


def _draw_plant(img, K, R, t, cam_pos, x, y, hgt, rad, stage, sun, ambient,
                look: FieldLook = DEFAULT_LOOK):
    """Draw one plant (nothing when none of it is in the image)."""
    hull = _clipped_hull(K, R, t, canopy_volume_points(x, y, hgt, rad))
    box = None if hull is None else _hull_roi(hull, img.shape[1], img.shape[0])
    if box is None:
        return
    x0, y0, x1, y1 = box
    bw, bh = cv2.boundingRect(hull)[2:]
    plant = _plant_look(x, y, int(stage), look)
    base = plant.base
    dead = stage == 6
    if max(bw, bh) < _TINY_PX * _SCALE:  # a few pixels: leaves would not show
        colour = base * ambient * (1.0 if dead else 0.9)
        cv2.fillPoly(img, [hull], tuple(colour), cv2.LINE_AA, _SHIFT)
        return
    local = hull - np.array([[x0 * _SCALE, y0 * _SCALE]], np.int32)
    outline = [local]
    if plant.lobe is not None:
        outline = _silhouette(K, R, t, x, y, hgt, rad, plant.lobe, (x0, y0)) or outline
    roi = img[y0:y1, x0:x1]
    mask = np.zeros(roi.shape[:2], np.uint8)
    _fill_union(mask, outline, 255)
    sparse = dead or plant.disease == "defoliation"
    if sparse:  # leafless: ground shows through a thin veil
        veil = roi.copy()
        _fill_union(veil, outline, tuple(base * ambient), cv2.LINE_AA)
        cv2.addWeighted(veil, 0.75 if dead else 0.55, roi, 0.25 if dead else 0.45, 0.0, dst=roi)
        canvas = roi
    else:
        canvas = roi.copy()
        _fill_union(canvas, outline, tuple(base * (0.8 * ambient)), cv2.LINE_AA)
    size_px = max(bw, bh) / _SCALE
    prng = _plant_rng(x, y)
    n_leaf = int(np.clip(size_px / 1.5, 6, 400))
    # leaf clusters on the cylinder's surface: the top cap and the sides
    on_top = prng.random(n_leaf) < 0.4
    ang = prng.uniform(0, 2 * np.pi, n_leaf)
    r_ang = rad if plant.lobe is None else rad * np.interp(
        ang, np.linspace(0.0, 2.0 * np.pi, CANOPY_RING + 1),
        np.append(plant.lobe, plant.lobe[0]))
    rr = np.where(on_top, r_ang * np.sqrt(prng.random(n_leaf)) * 0.95, r_ang)
    zz = np.where(on_top, hgt, hgt * prng.uniform(0.08, 0.97, n_leaf))
    pts = np.column_stack([x + rr * np.cos(ang), y + rr * np.sin(ang), zz])
    side_normals = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n_leaf)])
    normals = np.where(on_top[:, None], np.array([[0.0, 0.0, 1.0]]), side_normals)
    kinds = prng.random(n_leaf)
    tilt = prng.uniform(0, 180, n_leaf)
    facing = np.einsum("ij,ij->i", normals, cam_pos - pts) > 0
    uv, depth = _project(K, R, t, pts)
    keep = facing & (depth > NEAR_M)
    if plant.leaf_share < 1.0:
        keep &= prng.random(n_leaf) < plant.leaf_share
    light = ambient + (1.0 - ambient) * np.clip(normals @ sun, 0.0, 1.0)
    colours = base[None, :] * (light * (0.8 + 0.4 * kinds))[:, None]
    if dead:
        colours = np.array(_TWIG, float)[None, :] * light[:, None]
    elif stage == 5:
        spot = kinds < plant.spots
        colours[spot] = (
            np.where((kinds[spot] < 0.2)[:, None], np.array(_RUST, float), np.array(_LESION, float))
            * light[spot, None]
        )
    colours = np.clip(colours, 0, 255)
    leaf_m = rad * (0.06 if sparse else 0.11)
    r_px = np.clip(K[0, 0] * leaf_m / np.maximum(depth, NEAR_M), 0.7, 500.0) * _SCALE
    centre = np.clip((uv - np.array([x0, y0])) * _SCALE, -1e6, 1e6)
    on = np.flatnonzero(keep)
    _fill_grouped(canvas, _ellipses(centre[on], r_px[on], 0.6 * r_px[on], tilt[on]), colours[on])
    extra = {3: (0.7, _BLOSSOM), 4: (0.65, _CHERRY)}.get(int(stage))  # blossom, cherries
    if extra is not None:
        dots = on[kinds[on] > extra[0]]
        rim = 0.3 * r_px[dots]
        polys = _ellipses(centre[dots], rim, rim, np.zeros(dots.size), _DOT_SIDES)
        _fill_grouped(canvas, polys, np.tile(np.array(extra[1], float), (dots.size, 1)))
    if sparse:
        # twigs from the stem to the rim of the volume, so the sparse plant spans its box
        n_twig = int(np.clip(size_px / 6.0, 6, 40))
        tang = prng.uniform(0, 2 * np.pi, n_twig)
        tz = prng.uniform(0.3, 1.0, n_twig) * hgt
        tips = np.column_stack([x + rad * np.cos(tang), y + rad * np.sin(tang), tz])
        stem = np.column_stack([np.full(n_twig, x), np.full(n_twig, y), tz * 0.4])
        uv_a, d_a = _project(K, R, t, stem)
        uv_b, d_b = _project(K, R, t, tips)
        thick = max(1, int(size_px / 120))
        for pa, pb, da, db in zip(uv_a, uv_b, d_a, d_b, strict=True):
            if da > NEAR_M and db > NEAR_M:
                pa_i = (int((pa[0] - x0) * _SCALE), int((pa[1] - y0) * _SCALE))
                pb_i = (int((pb[0] - x0) * _SCALE), int((pb[1] - y0) * _SCALE))
                cv2.line(canvas, pa_i, pb_i, _TWIG, thick, cv2.LINE_AA, _SHIFT)
        rim = outline[1] if len(outline) > 1 else local  # the top ring when lobed
        cv2.polylines(canvas, [rim], True, _TWIG, thick, cv2.LINE_AA, _SHIFT)
    if not sparse:
        cv2.copyTo(canvas, mask, roi)


def _ellipses(centre, a, b, tilt_deg, sides: int | None = None) -> np.ndarray:
    """(n, sides, 2) int32 polygons of filled ellipses (sub-pixel units, as ``cv2.ellipse``
    draws them: semi-axes ``a, b``, rotated ``tilt_deg`` clockwise on screen)."""
    sides = _LEAF_SIDES if sides is None else sides
    th = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    c, s = np.cos(np.radians(tilt_deg))[:, None], np.sin(np.radians(tilt_deg))[:, None]
    ex, ey = a[:, None] * np.cos(th), b[:, None] * np.sin(th)
    x = centre[:, :1] + ex * c - ey * s
    y = centre[:, 1:2] + ex * s + ey * c
    return np.stack([x, y], axis=-1).astype(np.int32)


def _fill_grouped(canvas, polys: np.ndarray, colours: np.ndarray) -> None:
    """Fill polygons in their colours, one ``fillPoly`` per colour (quantised to
    ``_COLOUR_STEP`` levels, under the sensor noise): hundreds of leaves in a few calls."""
    if len(polys) == 0:
        return
    q = np.clip(np.round(colours / _COLOUR_STEP) * _COLOUR_STEP, 0, 255)
    groups, which = np.unique(q, axis=0, return_inverse=True)
    which = which.ravel()
    for g, colour in enumerate(groups):
        cv2.fillPoly(canvas, list(polys[which == g]), tuple(colour.tolist()), cv2.LINE_AA, _SHIFT)


def _draw_shadows(img, K, R, t, plants, idx, sun, blur_px: float = 2.0) -> None:
    """Darken the ground where each plant's cylinder blocks the sun (edges ``blur_px`` soft)."""
    if sun[2] <= 0.05 or len(idx) == 0:
        return
    mask = np.zeros(img.shape[:2], np.uint8)
    shift = -sun[:2] / sun[2]  # ground offset per metre of height, away from the sun
    for i in idx:
        x, y = float(plants.x_m[i]), float(plants.y_m[i])
        hgt, rad = float(plants.height_m[i]), float(plants.canopy_radius_m[i])
        pts = canopy_volume_points(x, y, 0.0, rad, 12)[:12]
        top = pts.copy()
        top[:, :2] += shift * hgt * 0.85
        hull = _clipped_hull(K, R, t, np.vstack([pts, top]))
        if hull is not None:
            cv2.fillPoly(mask, [hull], 255, cv2.LINE_8, _SHIFT)
    mask = cv2.GaussianBlur(mask, (0, 0), blur_px)
    keep = cv2.cvtColor(255 - (mask * 0.45).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    cv2.multiply(img, keep, dst=img, scale=1.0 / 255.0)


@functools.lru_cache(maxsize=4)
def _grain(shape: tuple[int, ...]) -> np.ndarray:
    """Sensor noise, sigma 3 levels; made once per image size (drawing it per frame is slow)."""
    return np.random.default_rng(11).normal(0.0, 3.0, shape).round().astype(np.int16)


def _colour_jitter(img, rng, noise: bool) -> None:
    """Per-frame white balance, exposure and gamma (one LUT per channel), plus sensor noise."""
    gains = rng.uniform(0.92, 1.08, 3) * rng.uniform(0.85, 1.15)
    gamma = rng.uniform(0.9, 1.1)
    levels = np.arange(256, dtype=np.float64) / 255.0
    lut = np.stack([np.clip(255.0 * (levels**gamma) * g, 0, 255) for g in gains], axis=-1)
    cv2.LUT(img, lut.astype(np.uint8).reshape(256, 1, 3), dst=img)
    if noise:
        h, w = img.shape[:2]
        grain = _grain((h + _GRAIN_PAD, w + _GRAIN_PAD) + img.shape[2:])
        dy, dx = (int(v) for v in rng.integers(0, _GRAIN_PAD + 1, 2))  # a window per frame
        cv2.add(img, grain[dy : dy + h, dx : dx + w], dst=img, dtype=cv2.CV_8U)


def render(
    camera_K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    width: int,
    height: int,
    plants,
    rng: np.random.Generator | int | None = None,
    *,
    background: str = "field",
    row_heading_deg: float = 0.0,
    visibility: bool = False,
    look: FieldLook | None = None,
    markers=(),
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """One BGR uint8 frame (height, width, 3) of the plantation from a pinhole camera.

    Parameters
    ----------
    camera_K : (3, 3) array
        Intrinsics, pixels.
    R, t : (3, 3), (3,) arrays
        World ENU (m) -> camera (OpenCV axes): ``x_cam = R @ x_world + t``, t in metres.
    width, height : int
        Image size, pixels.
    plants : plant map
        Arrays ``x_m, y_m`` (ENU, m), ``height_m``, ``canopy_radius_m`` (m), ``stage``
        (codes 0..6 as ``sim_backend.plantation.STAGES``).
    rng : numpy Generator or seed
        Draws the frame's light (sun, exposure, white balance) and sensor noise.
    background : {"field", "plain"}
        ``"plain"``: plants on flat grey, no shadows, sky or noise (for label tests).
    row_heading_deg : float
        Compass bearing of the rows, degrees (0: rows run north-south).
    visibility : bool
        Also return, per plant of ``plants``, the share of its silhouette's pixels that
        no nearer plant covers (0 for plants not drawn): labels of plants hidden behind
        others can then be dropped, which the camera's boxes alone cannot know.
    look : FieldLook, optional
        The field's ground, plants and camera (``sim_backend.looks``; ``FieldLook.random``
        for detector training). Default: the simulator's field (``DEFAULT_LOOK``), drawn
        as before looks existed. Lens distortion is not drawn here (``lens_distort`` bends
        frame and labels together).
    markers : sequence of ``sim_backend.markers.GroundMarker``
        Ground control targets, drawn on the ground under the plants.

    Returns
    -------
    image : (height, width, 3) uint8
        BGR.
    visible_frac : (n,) float, only with ``visibility``
        In [0, 1] per plant.
    """
    if background not in ("field", "plain"):
        raise ValueError(f"background must be 'field' or 'plain', got {background!r}")
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    look = DEFAULT_LOOK if look is None else look
    K = np.asarray(camera_K, float)
    R = np.asarray(R, float)
    t = np.asarray(t, float).reshape(3)
    cam_pos = -R.T @ t
    sun_az = rng.uniform(0, 2 * np.pi)
    sun_el = np.radians(rng.uniform(35, 75))
    sun = np.array(
        [np.cos(sun_el) * np.sin(sun_az), np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el)]
    )
    ambient = rng.uniform(0.45, 0.6)

    img = np.empty((height, width, 3), np.uint8)
    idx, x, y, hgt, rad, order = _in_view(K, R, t, plants, width, height)
    if background == "plain":
        img[:] = _PLAIN_GREY
    else:
        haze = (200, 205, 210)
        phase = _row_phase(plants, row_heading_deg)
        scale = min(1.0, float(np.sqrt(_GROUND_MAX_PX / (width * height))))
        if scale > 0.99:
            _draw_ground(img, K, R, t, row_heading_deg, phase, haze, look)
            _draw_shadows(img, K, R, t, plants, idx, sun)
        else:
            gw, gh = max(1, round(width * scale)), max(1, round(height * scale))
            sx, sy = gw / width, gh / height
            # pixel centres map as cv2.resize maps them: u' + 0.5 = s (u + 0.5)
            S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
            ground = np.empty((gh, gw, 3), np.uint8)
            _draw_ground(ground, S @ K, R, t, row_heading_deg, phase, haze, look)
            _draw_shadows(ground, S @ K, R, t, plants, idx, sun, blur_px=2.0 * sx)
            cv2.resize(ground, (width, height), dst=img, interpolation=cv2.INTER_LINEAR)
    if markers:
        draw_markers(img, K, R, t, markers)
    if len(idx):
        stage = np.asarray(plants.stage)[idx].astype(int)
        for j in order:  # painter's order: far to near
            _draw_plant(img, K, R, t, cam_pos, x[j], y[j], hgt[j], rad[j], stage[j], sun, ambient,
                        look)
    _colour_jitter(img, rng, noise=background == "field")
    if look.effects and background == "field":
        img = frame_effects(img, look, rng)
    if not visibility:
        return img
    return img, visible_fractions(K, R, t, width, height, plants)


def visible_fractions(
    camera_K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, plants
) -> np.ndarray:
    """Per plant, the share of its in-image silhouette that no nearer plant covers.

    The silhouettes ``render`` draws, filled far to near into an owner buffer without
    any pixels: cheap enough to run for every frame, drawn or not, so labels of plants
    hidden behind others can be dropped the same way with or without images.

    Parameters
    ----------
    camera_K, R, t, width, height, plants
        As for ``render`` (pixels; world ENU -> camera, metres; plant map).

    Returns
    -------
    (n,) float
        In [0, 1]; 0 for plants with nothing in the image.
    """
    K = np.asarray(camera_K, float)
    R = np.asarray(R, float)
    t = np.asarray(t, float).reshape(3)
    visible = np.zeros(len(np.asarray(plants.x_m)))
    idx, x, y, hgt, rad, order = _in_view(K, R, t, plants, width, height)
    if not len(idx):
        return visible
    owner = np.zeros((height, width), np.int32)
    area = np.zeros(len(idx))
    for j in order:  # painter's order: far to near, as drawn
        hull = _clipped_hull(K, R, t, canopy_volume_points(x[j], y[j], hgt[j], rad[j]))
        box = None if hull is None else _hull_roi(hull, width, height)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        roi = owner[y0:y1, x0:x1]
        local = hull - np.array([[x0 * _SCALE, y0 * _SCALE]], np.int32)
        cv2.fillPoly(roi, [local], int(j) + 1, cv2.LINE_8, _SHIFT)
        area[j] = np.count_nonzero(roi == j + 1)  # its whole in-image silhouette, before cover
    seen = np.bincount(owner.ravel(), minlength=len(idx) + 1)[1:]
    visible[idx] = np.where(area > 0, seen / np.maximum(area, 1), 0.0)
    return np.clip(visible, 0.0, 1.0)
