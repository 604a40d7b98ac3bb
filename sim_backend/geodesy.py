"""pymap3d's ENU <-> geodetic on one origin, in scalar ``math``: the same numbers, 20x faster.

The simulator converts every GPS fix of every drone (5 Hz each) with a fixed-point
solve of seven pymap3d calls; pymap3d on Python floats goes through numpy 0-d arrays
and ``isclose`` tests, about 1 ms a call, a third of the demo's wall time. This module
is pymap3d's own formulas (WGS-84; ``enu2ecef`` + ``ecef2geodetic`` after You (2000),
``geodetic2ecef`` + ``uvw2enu``) in the same order of operations with the origin's terms
computed once (and numpy's own trigonometry and hypot), so results match
pymap3d's bit for bit (``tests/test_sim_geodesy.py``
checks it), for points off the poles and the earth's axis, as a field is.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LocalGeodesy"]

A = 6378137.0  # WGS-84 semi-major axis, m (pymap3d's Ellipsoid "wgs84")
B = 6356752.31424518  # semi-minor axis, m
E = math.sqrt(A**2 - B**2)
E2 = E**2
# pymap3d's inputs become 0-d arrays, which square as x * x; its intermediate numpy
# scalars (r, E) square with libm's pow, as CPython's ** does


# numpy's hypot, arctan, tan, arctan2 (and rarely sin, cos) differ from libm's in the last
# bit now and then: they stay numpy's, on floats, for pymap3d's exact numbers (sqrt is exact)
def _hypot(a: float, b: float) -> float:
    return float(np.hypot(a, b))


def _atan(a: float) -> float:
    return float(np.arctan(a))


def _tan(a: float) -> float:
    return float(np.tan(a))


def _atan2(a: float, b: float) -> float:
    return float(np.arctan2(a, b))


def _sin(a: float) -> float:
    return float(np.sin(a))


def _cos(a: float) -> float:
    return float(np.cos(a))


def _geodetic2ecef(lat_deg: float, lon_deg: float, alt: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = A**2 / _hypot(A * _cos(lat), B * _sin(lat))
    x = (n + alt) * _cos(lat) * _cos(lon)
    y = (n + alt) * _cos(lat) * _sin(lon)
    z = (n * (B / A) ** 2 + alt) * _sin(lat)
    return x, y, z


class LocalGeodesy:
    """ENU metres about ``(lat0, lon0, h0)`` to and from geodetic degrees and metres."""

    def __init__(self, lat0_deg: float, lon0_deg: float, h0_m: float):
        self.origin = (lat0_deg, lon0_deg, h0_m)
        self._x0, self._y0, self._z0 = _geodetic2ecef(lat0_deg, lon0_deg, h0_m)
        lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
        self._slat, self._clat = _sin(lat0), _cos(lat0)
        self._slon, self._clon = _sin(lon0), _cos(lon0)

    def enu2geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        """pymap3d.enu2geodetic(e, n, u, *origin)."""
        t = self._clat * u - self._slat * n
        w = self._slat * u + self._clat * n
        uu = self._clon * t - self._slon * e
        v = self._slon * t + self._clon * e
        x, y, z = self._x0 + uu, self._y0 + v, self._z0 + w
        r = math.sqrt(x * x + y * y + z * z)
        q = math.sqrt(0.5 * (r**2 - E2) + 0.5 * _hypot(r**2 - E2, 2 * E * z))
        hxy = _hypot(x, y)
        hue = _hypot(q, E)
        beta = _atan(hue / q * z / hxy)
        beta += ((B * q - A * hue + E2) * _sin(beta)) / (
            A * hue * 1 / _cos(beta) - E2 * _cos(beta)
        )
        lat = _atan(A / B * _tan(beta))
        lon = _atan2(y, x)
        alt = _hypot(z - B * _sin(beta), hxy - A * _cos(beta))
        if x * x / A**2 + y * y / A**2 + z * z / B**2 < 1:
            alt = -alt
        return math.degrees(lat), math.degrees(lon), alt

    def geodetic2enu(self, lat: float, lon: float, h: float) -> tuple[float, float, float]:
        """pymap3d.geodetic2enu(lat, lon, h, *origin)."""
        x, y, z = _geodetic2ecef(lat, lon, h)
        du, dv, dw = x - self._x0, y - self._y0, z - self._z0
        t = self._clon * du + self._slon * dv
        east = -self._slon * du + self._clon * dv
        up = self._clat * t + self._slat * dw
        north = -self._slat * t + self._clat * dw
        return east, north, up
