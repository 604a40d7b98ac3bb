"""The simulator's scalar geodesy gives pymap3d's numbers exactly (it replaced it for speed)."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from sim_backend.geodesy import LocalGeodesy


@pytest.mark.parametrize("origin", [(-20.5396, -47.4005, 1000.0), (47.3, 8.5, 400.0),
                                    (-33.9, 151.2, 0.0)])
def test_enu_geodetic_round_trip_is_bit_identical_to_pymap3d(origin):
    geo = LocalGeodesy(*origin)
    rng = np.random.default_rng(0)
    for e, n, u in zip(rng.uniform(-3000, 3000, 1500), rng.uniform(-3000, 3000, 1500),
                       rng.uniform(-50, 200, 1500), strict=True):
        want = pymap3d.enu2geodetic(e, n, u, *origin)
        got = geo.enu2geodetic(float(e), float(n), float(u))
        assert got == tuple(float(v) for v in want)
        back = pymap3d.geodetic2enu(want[0], want[1], origin[2] + u, *origin)
        assert geo.geodetic2enu(got[0], got[1], origin[2] + float(u)) == tuple(
            float(v) for v in back)
