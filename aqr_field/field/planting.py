"""The field's planting geometry: which row a point is in and which plant along that row.

A crew walks a coffee block by row and by plant, not by latitude. Rows run along the
field's ``v`` axis (its ``heading_deg``), spaced ``row_spacing_m`` across it; plants
stand ``plant_spacing_m`` apart along a row. The rows and the plants along each are
centred in the field, as the simulator plants them (``sim_backend.plantation``).
Row 1 is the row nearest the field's origin edge (column 0 of the grid); plant 1 of
each row is the one nearest the origin corner's end of the row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aqr_field.field.geo import GridMap

__all__ = ["Planting", "planting_of", "DEFAULT_ROW_SPACING_M", "DEFAULT_PLANT_SPACING_M"]

DEFAULT_ROW_SPACING_M = 3.5  # SPEC: rows 3.5 m apart
DEFAULT_PLANT_SPACING_M = 1.5  # SPEC: plants 1.5 m apart along a row


@dataclass(frozen=True)
class Planting:
    """Rows along the field's ``v`` axis, ``row_spacing_m`` apart; plants ``plant_spacing_m``
    apart along them; ``width_m`` x ``length_m`` the field (across x along the rows)."""

    row_spacing_m: float
    plant_spacing_m: float
    width_m: float
    length_m: float

    @property
    def rows(self) -> int:
        """Rows that fit across the field."""
        return max(1, int(self.width_m // self.row_spacing_m))

    @property
    def plants_per_row(self) -> int:
        """Plants that fit along a row."""
        return max(1, int(self.length_m // self.plant_spacing_m))

    def _origin(self) -> tuple[float, float]:
        """Field-frame ``u`` of row 1 and ``v`` of plant 1."""
        return ((self.width_m - (self.rows - 1) * self.row_spacing_m) / 2.0,
                (self.length_m - (self.plants_per_row - 1) * self.plant_spacing_m) / 2.0)

    def position(self, row, plant) -> tuple[np.ndarray, np.ndarray]:
        """Field-frame ``u, v`` (m) of 1-based row and plant numbers (the inverse)."""
        u0, v0 = self._origin()
        return (u0 + (np.asarray(row, float) - 1) * self.row_spacing_m,
                v0 + (np.asarray(plant, float) - 1) * self.plant_spacing_m)

    def row_and_plant(self, u_m, v_m) -> tuple[np.ndarray, np.ndarray]:
        """1-based row number and plant number along the row of field-frame points.

        Parameters
        ----------
        u_m, v_m : float or array
            Field-frame metres from the origin corner: across the rows, along the rows.

        Returns
        -------
        rows, plants : int arrays
            The nearest row and plant slot, clipped to the field's (a point mapped a
            metre outside the block belongs to its edge row).
        """
        u0, v0 = self._origin()
        row = np.rint((np.asarray(u_m, float) - u0) / self.row_spacing_m)
        plant = np.rint((np.asarray(v_m, float) - v0) / self.plant_spacing_m)
        return (np.clip(row, 0, self.rows - 1).astype(int) + 1,
                np.clip(plant, 0, self.plants_per_row - 1).astype(int) + 1)


def planting_of(field_spec, grid: GridMap) -> Planting:
    """The planting geometry of a mission's ``field:`` over its grid.

    ``field:`` holds no planting keys yet: the SPEC's defaults (3.5 m x 1.5 m, rows along
    the field's axis) apply. When the mission schema gains ``field.row_spacing_m`` and
    ``field.plant_spacing_m`` (issue 23), they are read here and nowhere else; a row
    direction other than the field's axis would rotate ``u, v`` here too.
    """
    return Planting(
        row_spacing_m=float(getattr(field_spec, "row_spacing_m", None) or DEFAULT_ROW_SPACING_M),
        plant_spacing_m=float(getattr(field_spec, "plant_spacing_m", None)
                              or DEFAULT_PLANT_SPACING_M),
        width_m=grid.width_m,
        length_m=grid.length_m,
    )
