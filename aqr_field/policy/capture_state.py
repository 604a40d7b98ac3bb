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

``capture.state: seen`` (SPEC, beyond the paper) appends what the drone can know, per
capture subcell (flat ``sub_row * sub_cols + sub_col``): 1 where a frame was already
taken this episode, then the scout map's detected positives in the subcell,
``min(count / POSITIVE_CAP, 1)``. ``paper`` stays the 10-d state unchanged.

No torch here: ``aqr-fly fly`` imports this module.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = [
    "STATE_DIM",
    "STATE_KINDS",
    "POSITIVE_CAP",
    "capture_state",
    "capture_state_at",
    "capture_state_of",
    "seen_state",
    "state_dim",
    "state_kind_of_dim",
    "subcell_counts",
]

STATE_DIM = 10  # the paper's Eq. 2
STATE_KINDS = ("paper", "seen")
POSITIVE_CAP = 3  # detected positives that fill a subcell's feature (one frame holds ~1-3)


def state_dim(kind: str, sub_cols: int = 5, sub_rows: int = 5) -> int:
    """Input size of the capture network for a state kind and capture subgrid."""
    if kind not in STATE_KINDS:
        raise ValueError(f"capture state {kind!r} is not one of {', '.join(STATE_KINDS)}")
    return STATE_DIM if kind == "paper" else STATE_DIM + 2 * sub_cols * sub_rows


def state_kind_of_dim(dim: int) -> tuple[str, int] | None:
    """(kind, subcells) an input size can be (``seen`` on a square subgrid), or None."""
    if dim == STATE_DIM:
        return "paper", 0
    n = (dim - STATE_DIM) // 2
    side = int(round(n**0.5))
    if dim > STATE_DIM and (dim - STATE_DIM) % 2 == 0 and side * side == n:
        return "seen", n
    return None


def subcell_counts(
    u: np.ndarray, v: np.ndarray, u_edges: tuple[float, float], v_edges: tuple[float, float],
    sub_cols: int, sub_rows: int,
) -> np.ndarray:
    """``(sub_rows, sub_cols)`` counts of points (field-frame metres) per subgrid cell.

    The subgrid spans ``u_edges`` x ``v_edges`` (the capture region); points outside are
    not counted.
    """
    u, v = np.asarray(u, float).ravel(), np.asarray(v, float).ravel()
    (u0, u1), (v0, v1) = u_edges, v_edges
    col = np.floor((u - u0) / max(u1 - u0, 1e-9) * sub_cols).astype(int)
    row = np.floor((v - v0) / max(v1 - v0, 1e-9) * sub_rows).astype(int)
    inside = (col >= 0) & (col < sub_cols) & (row >= 0) & (row < sub_rows)
    out = np.zeros((sub_rows, sub_cols), dtype=np.int64)
    np.add.at(out, (row[inside], col[inside]), 1)
    return out


def capture_state_of(
    kind: str, paper: np.ndarray, framed_cells: Iterable[tuple[int, int]],
    positives: np.ndarray,
) -> np.ndarray:
    """The network's input of state ``kind`` from Eq. 2, the subcells framed so far
    (``(sub_col, sub_row)`` pairs) and the ``(sub_rows, sub_cols)`` positive counts;
    training and flight both build it here."""
    if kind == "paper":
        return paper
    framed = np.zeros(np.shape(positives), bool)
    for sub_col, sub_row in framed_cells:
        framed[sub_row, sub_col] = True
    return seen_state(paper, framed, positives)


def seen_state(paper: np.ndarray, framed: np.ndarray, positives: np.ndarray) -> np.ndarray:
    """The ``seen`` state: Eq. 2, then framed flags, then capped positive counts; float32.

    ``framed`` and ``positives`` are ``(sub_rows, sub_cols)`` (bool, counts).
    """
    framed = np.asarray(framed, dtype=np.float32).ravel()
    pos = np.minimum(np.asarray(positives, dtype=np.float32).ravel() / POSITIVE_CAP, 1.0)
    if framed.shape != pos.shape:
        raise ValueError(f"framed {framed.shape} and positives {pos.shape} differ in shape")
    return np.concatenate([np.asarray(paper, np.float32), framed, pos]).astype(np.float32)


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
