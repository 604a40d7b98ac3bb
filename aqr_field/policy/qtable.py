"""The scout's tabular policy: a validated Q-table and the JSON document it travels in.

The document (SPEC: small, versioned, self-describing; about 3 KB for 10x10x5)::

    {
     "format": "aqr-field/scout-qtable",
     "version": 1,
     "grid": {"cols": 10, "rows": 10},
     "actions": ["N", "S", "E", "W", "INSPECT"],
     "index": "s = row * cols + col",
     "values": [
    [0.412,-0.1,0.533,-1,0.2],              <- one line per state s, one value per action
    ...
     ],
     "training": {...}                      <- free-form metadata from the trainer
    }

Values are written rounded to a common step at the table's scale: three significant
digits of its largest magnitude, or more when needed so that every state's greedy
action and the ten best cells' order survive the rounding. Trained tables hold far
less real precision than that (alpha = 0.1 updates), and it keeps 500 values near
3.5 KB. The loader accepts finite numbers within +-``MAX_ABS_VALUE`` (1e6). Loading
never trusts the file: every problem raises ``PolicyError`` with one line naming the
file and the field (``q.json: values[3][2]: not a finite number``).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import ConfigError, PolicyError

__all__ = [
    "ACTIONS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "INDEX_RULE",
    "Region",
    "ScoutQTable",
]

FORMAT_NAME = "aqr-field/scout-qtable"
FORMAT_VERSION = 1
ACTIONS = ("N", "S", "E", "W", "INSPECT")
INDEX_RULE = "s = row * cols + col"
MAX_FILE_BYTES = 1 << 20  # a 10x10 table is ~3 KB; refuse to parse anything absurd
# |Q| <= max |reward| / (1 - gamma): rewards are +1 per positive found (a few hundred at
# most in one step) and -1 at worst, gamma 0.9, so trained values stay within a few
# thousand; +-1e308 overflows the value range (max - min) the routes normalise by
MAX_ABS_VALUE = 1e6
_MIN_DIGITS, _MAX_DIGITS = 3, 8  # significant digits at the table's scale when writing
_PRESERVED_TOP = 10  # this many best cells keep their order through rounding


@dataclass(frozen=True)
class Region:
    """The coordinator's capture region: the bounding box of the top-K cells.

    ``col_min..col_max`` and ``row_min..row_max`` are inclusive cell bounds;
    ``u0, v0, u1, v1`` are the same box in normalised field coordinates ([0, 1], u
    along the columns, v along the rows, from the field's origin corner); ``cells``
    lists the K cells ``(col, row)`` best first.
    """

    col_min: int
    col_max: int
    row_min: int
    row_max: int
    u0: float
    v0: float
    u1: float
    v1: float
    cells: tuple[tuple[int, int], ...]


class ScoutQTable:
    """Q-values ``(rows*cols, 5)`` over the scout grid, actions ``N, S, E, W, INSPECT``.

    State ``s = row * cols + col`` (SPEC grid convention: col 0 westmost, row 0
    southmost; N increases row, E increases col). The table is read-only once built.
    """

    def __init__(
        self,
        values: np.ndarray,
        cols: int = 10,
        rows: int = 10,
        metadata: dict | None = None,
    ):
        if not (_is_int(cols) and _is_int(rows) and cols > 0 and rows > 0):
            raise PolicyError(f"grid: cols and rows must be positive integers, got {cols}x{rows}")
        values = np.array(values, dtype=float)
        if values.shape != (rows * cols, len(ACTIONS)):
            raise PolicyError(
                f"values: shape {values.shape}, a {cols}x{rows} grid needs "
                f"({rows * cols}, {len(ACTIONS)})"
            )
        if not np.all(np.isfinite(values)):
            s, a = np.argwhere(~np.isfinite(values))[0]
            raise PolicyError(f"values[{s}][{a}]: not a finite number")
        if np.any(np.abs(values) > MAX_ABS_VALUE):
            s, a = np.argwhere(np.abs(values) > MAX_ABS_VALUE)[0]
            raise PolicyError(
                f"values[{s}][{a}]: {values[s, a]:.3g} is beyond the +-{MAX_ABS_VALUE:g} a scout "
                "Q-value can reach; not a trained table"
            )
        values.setflags(write=False)
        self.values = values
        self.cols = int(cols)
        self.rows = int(rows)
        self.metadata = dict(metadata or {})
        # max_a Q per cell, as a (rows, cols) grid, and its [0, 1] normalisation
        self.value_grid = values.max(axis=1).reshape(rows, cols)
        self.value_grid.setflags(write=False)
        lo, hi = self.value_grid.min(), self.value_grid.max()
        span = hi - lo
        self.normalised_grid = (
            (self.value_grid - lo) / span if span > 0 else np.zeros_like(self.value_grid)
        )
        self.normalised_grid.setflags(write=False)

    # -- lookups ---------------------------------------------------------------------

    def state(self, col: int, row: int) -> int:
        """Flat index of cell ``(col, row)``; ``ValueError`` off the grid."""
        if not (0 <= col < self.cols and 0 <= row < self.rows):
            raise ValueError(f"cell ({col}, {row}) is outside the {self.cols}x{self.rows} grid")
        return row * self.cols + col

    def greedy_action(self, s: int) -> int:
        """``argmax_a Q[s, a]`` (ties go to the first action in ``ACTIONS`` order)."""
        return int(np.argmax(self.values[s]))

    def value(self, col: int, row: int) -> float:
        """``max_a Q`` of cell ``(col, row)``: how promising the scout found it."""
        self.state(col, row)
        return float(self.value_grid[row, col])

    def neighbour_max_q(self, col: int, row: int) -> np.ndarray:
        """``max_a Q`` of the N, S, E, W neighbours, normalised to [0, 1] (capture state).

        Normalised over the table's own min..max of ``max_a Q``; an off-grid neighbour
        is 0, and a constant table gives zeros.
        """
        self.state(col, row)
        out = np.zeros(4)
        for i, (dc, dr) in enumerate(((0, 1), (0, -1), (1, 0), (-1, 0))):
            c, r = col + dc, row + dr
            if 0 <= c < self.cols and 0 <= r < self.rows:
                out[i] = self.normalised_grid[r, c]
        return out

    def top_k_region(self, k: int = 5) -> Region:
        """Bounding box of the ``k`` cells with the highest ``max_a Q`` (coordinator, K=5).

        Ties are broken by the lower flat index, so the region is deterministic.
        """
        n = self.rows * self.cols
        if not (_is_int(k) and 1 <= k <= n):
            raise ConfigError(f"top_k: {k} must be an integer between 1 and {n}")
        flat = self.value_grid.ravel()
        best = np.argsort(-flat, kind="stable")[:k]
        cols, rows = best % self.cols, best // self.cols
        c0, c1, r0, r1 = int(cols.min()), int(cols.max()), int(rows.min()), int(rows.max())
        return Region(
            col_min=c0,
            col_max=c1,
            row_min=r0,
            row_max=r1,
            u0=c0 / self.cols,
            v0=r0 / self.rows,
            u1=(c1 + 1) / self.cols,
            v1=(r1 + 1) / self.rows,
            cells=tuple((int(c), int(r)) for c, r in zip(cols, rows, strict=True)),
        )

    # -- the JSON document -----------------------------------------------------------

    def to_json(self) -> str:
        """The versioned document, one state per line, values rounded (see module doc)."""
        try:
            training = json.dumps(self.metadata, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise PolicyError(f"training: metadata is not plain JSON ({err})") from None
        rows = ",\n".join(
            "[" + ",".join(_number(x) for x in row) + "]" for row in _rounded(self.values)
        )
        return (
            "{\n"
            f' "format": "{FORMAT_NAME}",\n'
            f' "version": {FORMAT_VERSION},\n'
            f' "grid": {{"cols": {self.cols}, "rows": {self.rows}}},\n'
            f' "actions": {json.dumps(list(ACTIONS))},\n'
            f' "index": "{INDEX_RULE}",\n'
            f' "values": [\n{rows}\n ],\n'
            f' "training": {training}\n'
            "}\n"
        )

    @classmethod
    def from_json(cls, text: str, source: str = "qtable") -> ScoutQTable:
        """Parse and validate a document; ``source`` names it in error messages."""
        if not text.strip():
            raise PolicyError(f"{source}: empty file, expected a {FORMAT_NAME} JSON document")
        try:
            doc = json.loads(text, object_pairs_hook=_unique_keys)
        except _DuplicateKey as err:
            raise PolicyError(f"{source}: {err.args[0]}: appears twice") from None
        except json.JSONDecodeError as err:
            raise PolicyError(
                f"{source}: not valid JSON (line {err.lineno} column {err.colno}: {err.msg})"
            ) from None
        except RecursionError:
            raise PolicyError(f"{source}: not valid JSON (nested too deeply)") from None
        return cls._from_document(doc, source)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ScoutQTable:
        """Read and validate a Q-table file; any problem raises ``PolicyError``."""
        path = Path(path)
        try:
            data = read_bounded(path, MAX_FILE_BYTES)
        except FileRefused as err:
            raise PolicyError(f"{path}: {err}; refusing to read it as a scout Q-table") from None
        except OSError as err:
            raise PolicyError(f"{path}: cannot read ({err.strerror or err})") from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise PolicyError(f"{path}: not UTF-8 text, expected a JSON document") from None
        return cls.from_json(text, source=str(path))

    def save(self, path: str | os.PathLike) -> None:
        """Write the document atomically (``atomic_io``): never half a Q-table on disk."""
        write_atomic(path, self.to_json().encode("utf-8"))

    @classmethod
    def _from_document(cls, doc: object, source: str) -> ScoutQTable:
        def fail(msg: str) -> PolicyError:
            return PolicyError(f"{source}: {msg}")

        if not isinstance(doc, dict):
            raise fail(f"expected a JSON object, got {_kind(doc)}")
        for key in ("format", "version", "grid", "actions", "values"):
            if key not in doc:
                raise fail(f"{key}: missing")
        if doc["format"] != FORMAT_NAME:
            raise fail(f"format: expected {FORMAT_NAME!r}, got {doc['format']!r}")
        version = doc["version"]
        if not _is_int(version):
            raise fail(f"version: expected an integer, got {version!r}")
        if version != FORMAT_VERSION:
            raise fail(
                f"version: unknown version {version} (this aqr-field reads {FORMAT_VERSION})"
            )
        grid = doc["grid"]
        if not isinstance(grid, dict):
            raise fail(f"grid: expected an object with cols and rows, got {_kind(grid)}")
        for key in ("cols", "rows"):
            if not _is_int(grid.get(key)) or grid[key] <= 0:
                raise fail(f"grid.{key}: expected a positive integer, got {grid.get(key)!r}")
        cols, rows = grid["cols"], grid["rows"]
        if doc["actions"] != list(ACTIONS):
            raise fail(f"actions: expected {list(ACTIONS)} in this order, got {doc['actions']!r}")
        if "index" in doc and doc["index"] != INDEX_RULE:
            raise fail(f"index: expected {INDEX_RULE!r}, got {doc['index']!r}")
        training = doc.get("training", {})
        if not isinstance(training, dict):
            raise fail(f"training: expected an object, got {_kind(training)}")
        values = doc["values"]
        if not isinstance(values, list):
            raise fail(f"values: expected a list of {rows * cols} rows, got {_kind(values)}")
        if len(values) != rows * cols:
            raise fail(f"values: {len(values)} rows, but grid {cols}x{rows} needs {rows * cols}")
        for s, row in enumerate(values):
            if not isinstance(row, list) or len(row) != len(ACTIONS):
                got = f"{len(row)} entries" if isinstance(row, list) else _kind(row)
                raise fail(
                    f"values[{s}]: expected {len(ACTIONS)} numbers (one per action), got {got}"
                )
            for a, x in enumerate(row):
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise fail(f"values[{s}][{a}]: expected a number, got {_kind(x)}")
                if not (isinstance(x, float) or abs(x) < 1e300) or not math.isfinite(x):
                    raise fail(f"values[{s}][{a}]: not a finite number ({str(x)[:20]})")
        return cls(np.array(values, dtype=float), cols=cols, rows=rows, metadata=training)


class _DuplicateKey(Exception):
    pass


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """JSON objects with a key given twice are refused: which one counts is a guess."""
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _is_int(x: object) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _kind(x: object) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}
    if x is None:
        return "null"
    if isinstance(x, str):
        return f"a string ({x[:20]!r})"
    return names.get(type(x), type(x).__name__)


def _rounded(values: np.ndarray) -> np.ndarray:
    """Round to the coarsest common step that leaves the policy's decisions unchanged.

    Tries 3, 4, ... significant digits of the largest magnitude. A state whose best two
    actions round to a tie keeps its greedy action by lifting that value one step (a
    near-tie costs one step of precision, not a digit over the whole table); the first
    step that also keeps the order of the ``_PRESERVED_TOP`` best cells is used.
    """
    peak = float(np.max(np.abs(values)))
    if peak == 0.0:
        return values + 0.0
    greedy = np.argmax(values, axis=1)
    top = np.argsort(-values.max(axis=1), kind="stable")[:_PRESERVED_TOP]
    states = np.arange(len(values))
    for digits in range(_MIN_DIGITS, _MAX_DIGITS + 1):
        decimals = digits - 1 - math.floor(math.log10(peak))
        rounded = np.round(values, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0
        lost = np.argmax(rounded, axis=1) != greedy
        lifted = rounded.max(axis=1) + 10.0**-decimals
        rounded[states[lost], greedy[lost]] = np.round(lifted[lost], decimals)
        if np.array_equal(np.argmax(rounded, axis=1), greedy) and np.array_equal(
            np.argsort(-rounded.max(axis=1), kind="stable")[:_PRESERVED_TOP], top
        ):
            return rounded
    return values + 0.0


def _number(x: float) -> str:
    """Shortest round-tripping text of a float; whole numbers without a trailing ``.0``."""
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)
