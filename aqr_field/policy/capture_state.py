"""The capture DQN's 10-d input (Eq. 2), built the same way in training and in flight.

``phi = [x_n, z_n, col_n, row_n, Q_N, Q_S, Q_E, Q_W, steps_n, eps]``, every feature in
[0, 1]. Our reading of the paper's terms (it names them, not their normalisation):

- ``x_n, z_n``: the drone's capture-subgrid cell, ``sub_col / (sub_cols - 1)`` and
  ``sub_row / (sub_rows - 1)`` (0 = the region's west / south edge cell);
- ``col_n, row_n``: the scout-grid cell below the drone, ``col / (cols - 1)``,
  ``row / (rows - 1)``;
- ``Q_N..Q_W``: ``ScoutQTable.neighbour_max_q(col, row)`` (normalised, 0 off-grid);
- ``steps_n``: capture steps taken / step budget;
- ``eps``: the exploration rate the network acts with.

No torch here: ``aqr-fly fly`` imports this module.
"""

from __future__ import annotations

import numpy as np

__all__ = ["STATE_DIM", "capture_state", "capture_state_at"]

STATE_DIM = 10


def capture_state(
    x_n: float,
    z_n: float,
    col_n: float,
    row_n: float,
    neighbour_q4: np.ndarray,
    steps_n: float,
    eps: float,
) -> np.ndarray:
    """Eq. 2 from already-normalised features; float32 ``(10,)``.

    Raises ``ValueError`` when ``neighbour_q4`` is not 4 values or a feature is not finite.
    """
    q = np.asarray(neighbour_q4, dtype=np.float32).ravel()
    if q.shape != (4,):
        raise ValueError(f"neighbour_q4 must hold 4 values (N, S, E, W), got {q.shape[0]}")
    out = np.empty(STATE_DIM, dtype=np.float32)
    out[0:4] = (x_n, z_n, col_n, row_n)
    out[4:8] = q
    out[8] = steps_n
    out[9] = eps
    if not np.all(np.isfinite(out)):
        raise ValueError(f"capture state has a non-finite feature: {out.tolist()}")
    return out


def capture_state_at(
    sub_col: int,
    sub_row: int,
    col: int,
    row: int,
    neighbour_q4: np.ndarray,
    step: int,
    *,
    sub_cols: int = 5,
    sub_rows: int = 5,
    cols: int = 10,
    rows: int = 10,
    max_steps: int = 50,
    eps: float = 0.0,
) -> np.ndarray:
    """Eq. 2 from grid cells and the step count (the normalisation documented above).

    Parameters
    ----------
    sub_col, sub_row : int
        Capture-subgrid cell of the drone.
    col, row : int
        Scout-grid cell below the drone.
    neighbour_q4 : (4,) array
        ``ScoutQTable.neighbour_max_q(col, row)``.
    step : int
        Capture steps taken so far this episode.
    """
    return capture_state(
        sub_col / max(sub_cols - 1, 1),
        sub_row / max(sub_rows - 1, 1),
        col / max(cols - 1, 1),
        row / max(rows - 1, 1),
        neighbour_q4,
        min(step / max_steps, 1.0),
        eps,
    )
