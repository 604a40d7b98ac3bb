"""What differs between real fields and real cameras, drawn at random for the renderer.

A detector trained on one field's colours learns the colours (issue 24: saturation x0.6
took its diseased AP from 0.98 to 0.00). ``FieldLook`` holds what one field and the
camera over it look like: the ground (soil, mulch and grass colours, weeds, bare gaps,
large shadows, its own texture seed), the foliage tint, how irregular the canopies are,
which disease looks occur (rust spots, chlorosis, defoliation), the camera's colour
profile (saturation, hue, white balance, gamma, exposure) and its optics (motion blur,
defocus, vignetting, lens distortion, JPEG). ``FieldLook.random(rng)`` draws one per
field; ``frame_effects`` draws the per-frame variation around it and applies it to a
rendered frame. ``DEFAULT_LOOK`` is the simulator's own field (the renderer's look before
this module), which ``render`` uses when given no look.

``lens_distort`` bends a frame and its boxes by the same radial model (Brown-Conrady k1),
so labels stay on the plants.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["FieldLook", "DEFAULT_LOOK", "frame_effects", "lens_distort", "DISEASE_LOOKS"]

DISEASE_LOOKS = ("rust", "chlorosis", "defoliation")


@dataclass(frozen=True)
class FieldLook:
    """One field and its camera. Colours BGR; ranges are drawn per frame."""

    texture_seed: int = 7
    soil: tuple[float, float, float] = (45.0, 70.0, 125.0)  # red latosol
    mulch: tuple[float, float, float] = (40.0, 60.0, 85.0)  # leaf litter under the rows
    grass: tuple[float, float, float] = (45.0, 118.0, 92.0)  # inter-row cover
    grass_edge_m: float = 0.85  # grass starts this far from the row line
    weeds: float = 0.0  # share of the soil strips under weed patches
    gaps: float = 0.0  # share of the grass strips bare
    ground_shadows: float = 0.0  # depth of large soft shadows on the ground (0..1)
    foliage: tuple[float, float, float] = (1.0, 1.0, 1.0)  # gain on the plants' colours
    lobes: float = 0.0  # canopy outline irregularity, share of the radius
    disease_mix: tuple[float, float, float] = (1.0, 0.0, 0.0)  # rust, chlorosis, defoliation
    saturation: float = 1.0  # the camera's colour profile, around which frames vary
    hue_deg: float = 0.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    exposure: float = 1.0
    motion_blur_px: float = 0.0  # per frame up to this streak length
    defocus_px: float = 0.0  # per frame up to this Gaussian sigma
    vignetting: float = 0.0  # corner darkening, share
    distortion_k1: float = 0.0  # per frame |k1| up to this (normalised radius)
    jpeg_quality: tuple[int, int] = (100, 100)  # per frame in this range; 100: no JPEG

    @property
    def ground_key(self) -> tuple:
        """What the ground texture depends on (its cache key)."""
        return (self.texture_seed, self.soil, self.mulch, self.grass, self.grass_edge_m,
                self.weeds, self.gaps, self.ground_shadows)

    @property
    def effects(self) -> bool:
        """Whether frames get the camera's profile and optics on top of the light jitter."""
        return self != DEFAULT_LOOK

    @classmethod
    def random(cls, rng: np.random.Generator) -> FieldLook:
        """A field and camera drawn from what real plantations and drones show."""
        def colour(base, spread):
            return tuple(float(v) for v in np.clip(
                np.asarray(base) * rng.uniform(1 - spread, 1 + spread, 3), 5, 250))

        def gains(spread):
            return tuple(float(v) for v in rng.uniform(1 - spread, 1 + spread, 3))

        soil = [(45, 70, 125), (60, 85, 110), (70, 95, 105), (90, 115, 140), (40, 50, 70)]
        mix = rng.dirichlet((1.0, 1.0, 1.0))
        return cls(
            texture_seed=int(rng.integers(2**31)),
            soil=colour(soil[int(rng.integers(len(soil)))], 0.2),
            mulch=colour((40, 60, 85), 0.3),
            grass=colour((45, 118, 92), 0.3),
            grass_edge_m=float(rng.uniform(0.6, 1.4)),
            weeds=float(rng.uniform(0.0, 0.5)),
            gaps=float(rng.uniform(0.0, 0.5)),
            ground_shadows=float(rng.uniform(0.0, 0.4)),
            foliage=gains(0.18),
            lobes=float(rng.uniform(0.05, 0.3)),
            disease_mix=tuple(float(v) for v in mix),
            saturation=float(np.exp(rng.uniform(np.log(0.6), np.log(1.4)))),
            hue_deg=float(rng.uniform(-8, 8)),
            white_balance=gains(0.1),
            gamma=float(rng.uniform(0.8, 1.25)),
            exposure=float(rng.uniform(0.7, 1.3)),
            motion_blur_px=float(rng.uniform(0.0, 4.0)),
            defocus_px=float(rng.uniform(0.0, 1.2)),
            vignetting=float(rng.uniform(0.0, 0.35)),
            distortion_k1=float(rng.uniform(0.0, 0.04)),
            jpeg_quality=(int(rng.integers(35, 70)), 95),
        )


DEFAULT_LOOK = FieldLook()


@functools.lru_cache(maxsize=4)
def _vignette(shape: tuple[int, int]) -> np.ndarray:
    """Squared normalised distance from the centre, 1 at the corners."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return (((x - w / 2) / (w / 2)) ** 2 + ((y - h / 2) / (h / 2)) ** 2) / 2


def frame_effects(img: np.ndarray, look: FieldLook, rng: np.random.Generator) -> np.ndarray:
    """The camera's colour profile and optics on one frame (in place where it can)."""
    # colour profile: the field's, jittered per frame
    sat = look.saturation * rng.uniform(0.9, 1.1)
    hue = look.hue_deg + rng.uniform(-3, 3)
    if abs(sat - 1) > 0.01 or abs(hue) > 0.5:
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + int(round(hue / 2))) % 180).astype(np.uint8)
        hsv[..., 1] = cv2.convertScaleAbs(hsv[..., 1], alpha=sat)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    gains = np.asarray(look.white_balance) * look.exposure * rng.uniform(0.9, 1.1)
    gamma = look.gamma * rng.uniform(0.95, 1.05)
    levels = np.arange(256, dtype=np.float64) / 255.0
    lut = np.stack([np.clip(255.0 * (levels**gamma) * g, 0, 255) for g in gains], axis=-1)
    cv2.LUT(img, lut.astype(np.uint8).reshape(256, 1, 3), dst=img)
    # optics
    if look.vignetting > 0:
        fall = 1.0 - look.vignetting * rng.uniform(0.5, 1.0) * _vignette(img.shape[:2])
        img = (img * fall[..., None]).astype(np.uint8)
    length = look.motion_blur_px * rng.random()
    if length >= 1.0:
        k = int(np.ceil(length)) | 1
        kernel = np.zeros((k, k), np.float32)
        a = rng.uniform(0, np.pi)
        c = (k - 1) / 2
        cv2.line(kernel, (int(round(c - c * np.cos(a))), int(round(c - c * np.sin(a)))),
                 (int(round(c + c * np.cos(a))), int(round(c + c * np.sin(a)))), 1.0, 1)
        img = cv2.filter2D(img, -1, kernel / kernel.sum())
    sigma = look.defocus_px * rng.random()
    if sigma > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    lo, hi = look.jpeg_quality
    quality = int(rng.integers(lo, hi + 1))
    if quality < 100:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img


def lens_distort(img: np.ndarray, xyxy: np.ndarray, K: np.ndarray, k1: float):
    """The frame through a radial lens ``r_d = r (1 + k1 r^2)`` (normalised radius), and
    each box as the bounding box of its outline through the same lens.

    Returns ``(image, boxes)``; boxes (n, 4) pixels, clipped to the frame.
    """
    h, w = img.shape[:2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if k1 == 0:
        return img, np.asarray(xyxy, float).reshape(-1, 4)
    # output pixel (distorted) -> source pixel (ideal): invert r_d = r (1 + k1 r^2) by
    # fixed-point iteration on the normalised coordinates
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xd, yd = (xs - cx) / fx, (ys - cy) / fy
    xu, yu = xd.copy(), yd.copy()
    for _ in range(5):
        f = 1 + k1 * (xu * xu + yu * yu)
        xu, yu = xd / f, yd / f
    out = cv2.remap(img, (xu * fx + cx).astype(np.float32), (yu * fy + cy).astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    boxes = []
    s = np.linspace(0, 1, 9)
    for x0, y0, x1, y1 in np.asarray(xyxy, float).reshape(-1, 4):
        px = np.concatenate([x0 + (x1 - x0) * s, np.full(9, x1), x1 - (x1 - x0) * s,
                             np.full(9, x0)])
        py = np.concatenate([np.full(9, y0), y0 + (y1 - y0) * s, np.full(9, y1),
                             y1 - (y1 - y0) * s])
        u, v = (px - cx) / fx, (py - cy) / fy
        f = 1 + k1 * (u * u + v * v)
        qx, qy = u * f * fx + cx, v * f * fy + cy
        boxes.append([qx.min(), qy.min(), qx.max(), qy.max()])
    boxes = np.array(boxes, float).reshape(-1, 4).clip(0, [w, h, w, h])
    return out, boxes
