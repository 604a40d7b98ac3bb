"""ScoutQTable: the JSON document, its validation, neighbour max-Q and the top-K region."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from aqr_field.errors import ConfigError, PolicyError
from aqr_field.policy.qtable import ACTIONS, FORMAT_NAME, ScoutQTable

META = {"episodes": 3030, "alpha": 0.1, "gamma": 0.9, "seed": 0, "trainer": "aqr-field 0.1.0"}


def trained_like(seed: int = 0) -> np.ndarray:
    """A table shaped like a Q-learning result: -0.1/step plateau, off-grid walls, a hot spot."""
    rng = np.random.default_rng(seed)
    v = -1.0 + rng.normal(0, 0.3, (10, 10, 5))  # (row, col, action)
    v[-1, :, 0] = v[0, :, 1] = v[:, -1, 2] = v[:, 0, 3] = -1.9  # moves off the grid
    v[7:9, 7:9] += rng.uniform(1, 4, (2, 2, 5))
    return v.reshape(100, 5)


def doc(**changes) -> dict:
    d = json.loads(ScoutQTable(trained_like(), metadata=META).to_json())
    d.update(changes)
    return d


# -- round trip and size -------------------------------------------------------------


def test_save_load_round_trip_is_small_and_self_describing(tmp_path):
    table = ScoutQTable(trained_like(), metadata=META)
    path = tmp_path / "scout.json"
    table.save(path)
    raw = path.read_bytes()
    assert 2048 <= len(raw) <= 4096
    d = json.loads(raw)
    assert d["format"] == FORMAT_NAME and d["version"] == 1
    assert d["grid"] == {"cols": 10, "rows": 10}
    assert d["actions"] == ["N", "S", "E", "W", "INSPECT"]
    assert d["index"] == "s = row * cols + col"
    assert d["training"] == META
    assert len(d["values"]) == 100 and all(len(r) == 5 for r in d["values"])
    back = ScoutQTable.load(path)
    assert back.metadata == META
    # rounding: within 3 significant digits of the table's largest magnitude ...
    peak = np.abs(table.values).max()
    step = 10 ** (math.floor(math.log10(peak)) - 2)
    assert np.abs(back.values - table.values).max() <= 0.5 * step
    # ... and the decisions the table makes are exactly preserved
    assert np.array_equal(back.values.argmax(axis=1), table.values.argmax(axis=1))
    assert back.top_k_region(5) == table.top_k_region(5)
    assert list(tmp_path.iterdir()) == [path]  # no temp file left behind
    assert path.stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize("seed", range(5))
def test_random_tables_keep_greedy_actions_and_stay_under_4kb(seed):
    values = np.random.default_rng(seed).normal(0, 1, (100, 5))
    table = ScoutQTable(values, metadata=META)
    text = table.to_json()
    assert len(text.encode()) <= 4096
    back = ScoutQTable.from_json(text)
    assert np.array_equal(back.values.argmax(axis=1), values.argmax(axis=1))


def test_near_tied_actions_keep_greedy_without_bloating_the_file():
    # a trained-looking table (values 11..27) where one state's best two actions differ
    # by 2e-4, far below the 3-digit step: the tie must not force 6 digits on all 500
    rng = np.random.default_rng(7)
    values = rng.uniform(11.0, 27.0, size=(100, 5))
    values[42, 1] = values[42].max() + 1e-4
    values[42, 3] = values[42, 1] + 2e-4
    table = ScoutQTable(values)
    text = table.to_json()
    back = ScoutQTable.from_json(text)
    assert len(text.encode()) <= 4096
    assert np.array_equal(np.argmax(back.values, axis=1), np.argmax(values, axis=1))
    assert np.max(np.abs(back.values - values)) < 0.2


def test_save_replaces_atomically_and_never_half_writes(tmp_path, monkeypatch):
    path = tmp_path / "q.json"
    ScoutQTable(trained_like(1)).save(path)
    before = path.read_bytes()

    def boom(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr("aqr_field.policy.qtable.os.replace", boom)
    with pytest.raises(OSError):
        ScoutQTable(trained_like(2)).save(path)
    assert path.read_bytes() == before
    assert list(tmp_path.iterdir()) == [path]


def test_unserialisable_metadata_is_a_policy_error():
    with pytest.raises(PolicyError, match="training"):
        ScoutQTable(np.zeros((100, 5)), metadata={"x": object()}).to_json()


def test_non_square_grid_round_trips():
    values = np.arange(6 * 4 * 5, dtype=float).reshape(24, 5)
    back = ScoutQTable.from_json(ScoutQTable(values, cols=6, rows=4).to_json())
    assert (back.cols, back.rows) == (6, 4)
    assert np.array_equal(back.values, values)


# -- malformed documents: one clear line naming the field ----------------------------

BAD_DOCUMENTS = {
    "9x10 table": (
        lambda: doc(values=doc()["values"][:90]),
        "values: 90 rows, but grid 10x10 needs 100",
    ),
    "9x10 declared grid": (
        lambda: doc(grid={"cols": 10, "rows": 9}),
        "values: 100 rows, but grid 10x9 needs 90",
    ),
    "NaN": (lambda: _set(doc(), 3, 2, float("nan")), "values[3][2]: not a finite number"),
    "Infinity": (lambda: _set(doc(), 7, 0, float("inf")), "values[7][0]: not a finite number"),
    "-Infinity": (lambda: _set(doc(), 0, 4, float("-inf")), "values[0][4]: not a finite number"),
    "unknown version": (lambda: doc(version=2), "version: unknown version 2"),
    "version as string": (lambda: doc(version="1"), "version: expected an integer"),
    "wrong format": (lambda: doc(format="aqr/qtable"), "format: expected 'aqr-field/scout-qtable'"),
    "missing format": (
        lambda: {k: v for k, v in doc().items() if k != "format"},
        "format: missing",
    ),
    "action names": (lambda: doc(actions=["UP", "DOWN", "E", "W", "INSPECT"]), "actions: expected"),
    "reordered actions": (
        lambda: doc(actions=["S", "N", "E", "W", "INSPECT"]),
        "actions: expected",
    ),
    "string in values": (
        lambda: _set(doc(), 5, 1, "0.3"),
        "values[5][1]: expected a number, got a string",
    ),
    "boolean in values": (
        lambda: _set(doc(), 5, 1, True),
        "values[5][1]: expected a number, got a boolean",
    ),
    "null in values": (
        lambda: _set(doc(), 9, 3, None),
        "values[9][3]: expected a number, got null",
    ),
    "short row": (lambda: _row(doc(), 4, [0.1, 0.2, 0.3, 0.4]), "values[4]: expected 5 numbers"),
    "values not a list": (lambda: doc(values={"0": 1}), "values: expected a list"),
    "negative cols": (
        lambda: doc(grid={"cols": -10, "rows": 10}),
        "grid.cols: expected a positive integer",
    ),
    "wrong index rule": (lambda: doc(index="s = col * rows + row"), "index: expected"),
    "top level list": (lambda: [1, 2, 3], "expected a JSON object, got a list"),
    "huge integer": (lambda: _set(doc(), 2, 2, 10**400), "values[2][2]: not a finite number"),
}


def _set(d: dict, s: int, a: int, x) -> dict:
    d["values"][s][a] = x
    return d


def _row(d: dict, s: int, row) -> dict:
    d["values"][s] = row
    return d


@pytest.mark.parametrize("name", sorted(BAD_DOCUMENTS))
def test_malformed_document_is_one_clear_line(tmp_path, name):
    make, expected = BAD_DOCUMENTS[name]
    path = tmp_path / "qtable.json"
    path.write_text(json.dumps(make()))  # json.dumps writes NaN / Infinity as Python does
    with pytest.raises(PolicyError) as err:
        ScoutQTable.load(path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert expected in message


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"", "empty file"),
        (b"  \n", "empty file"),
        (b'{"format": "aqr-field/scout-qtable", "values": [[0.1, ', "not valid JSON (line 1"),
        (b"{'format': 1}", "not valid JSON"),
        (b"\xff\xfe\x00", "not UTF-8"),
        (b"[" * 100_000, "not valid JSON"),
        (b'{"version": 1, "version": 2}', "version: appears twice"),
    ],
)
def test_unparseable_files_are_one_clear_line(tmp_path, content, expected):
    path = tmp_path / "qtable.json"
    path.write_bytes(content)
    with pytest.raises(PolicyError) as err:
        ScoutQTable.load(path)
    assert expected in str(err.value) and "\n" not in str(err.value)


def test_missing_file_and_folder_are_policy_errors(tmp_path):
    with pytest.raises(PolicyError, match="cannot read"):
        ScoutQTable.load(tmp_path / "nope.json")
    with pytest.raises(PolicyError, match="cannot read"):
        ScoutQTable.load(tmp_path)


def test_constructor_validates_shape_and_finiteness():
    with pytest.raises(PolicyError, match=r"shape \(90, 5\)"):
        ScoutQTable(np.zeros((90, 5)))
    bad = np.zeros((100, 5))
    bad[12, 3] = np.nan
    with pytest.raises(PolicyError, match=r"values\[12\]\[3\]: not a finite number"):
        ScoutQTable(bad)


# -- lookups -------------------------------------------------------------------------


def _grid_table(value_grid: np.ndarray) -> ScoutQTable:
    """A table whose max_a Q per cell is ``value_grid[row, col]`` (the INSPECT column)."""
    rows, cols = value_grid.shape
    values = np.full((rows * cols, 5), -1e3)
    values[:, 4] = value_grid.ravel()
    return ScoutQTable(values, cols=cols, rows=rows)


def test_state_index_and_greedy_action_follow_spec_convention():
    values = np.zeros((100, 5))
    values[3 * 10 + 7, 2] = 1.0  # cell (col 7, row 3) prefers E
    table = ScoutQTable(values)
    assert table.state(7, 3) == 37
    assert ACTIONS[table.greedy_action(37)] == "E"
    assert table.greedy_action(0) == 0  # a tie goes to the first action, N
    assert table.value(7, 3) == 1.0
    with pytest.raises(ValueError, match="outside"):
        table.value(10, 0)


def test_neighbour_max_q_is_normalised_and_zero_off_grid():
    grid = np.arange(100, dtype=float).reshape(10, 10) * 2.0 - 50.0  # min -50, max 148
    table = _grid_table(grid)
    norm = lambda c, r: (grid[r, c] + 50.0) / 198.0  # noqa: E731 - the hand calculation
    got = table.neighbour_max_q(4, 6)
    assert got == pytest.approx([norm(4, 7), norm(4, 5), norm(5, 6), norm(3, 6)])
    corner = table.neighbour_max_q(0, 0)  # S and W are off the grid
    assert corner == pytest.approx([norm(0, 1), 0.0, norm(1, 0), 0.0])
    top_right = table.neighbour_max_q(9, 9)
    assert top_right[0] == 0.0 and top_right[2] == 0.0
    assert top_right[1] == pytest.approx(norm(9, 8))
    all_values = np.array([table.neighbour_max_q(c, r) for r in range(10) for c in range(10)])
    assert all_values.min() >= 0.0 and all_values.max() <= 1.0


def test_neighbour_max_q_of_constant_table_is_zeros_not_nan():
    got = ScoutQTable(np.full((100, 5), 0.7)).neighbour_max_q(5, 5)
    assert np.array_equal(got, np.zeros(4))


def test_top_k_region_bounds_the_best_cells():
    grid = np.zeros((10, 10))
    for (c, r), v in {(2, 3): 9, (6, 4): 8, (3, 8): 7, (5, 5): 6, (4, 2): 5, (9, 9): 4}.items():
        grid[r, c] = v
    region = _grid_table(grid).top_k_region(5)
    assert region.cells == ((2, 3), (6, 4), (3, 8), (5, 5), (4, 2))
    assert (region.col_min, region.col_max, region.row_min, region.row_max) == (2, 6, 2, 8)
    assert (region.u0, region.v0, region.u1, region.v1) == pytest.approx((0.2, 0.2, 0.7, 0.9))
    one = _grid_table(grid).top_k_region(1)
    assert (one.u0, one.v0, one.u1, one.v1) == pytest.approx((0.2, 0.3, 0.3, 0.4))


def test_top_k_ties_break_by_flat_index():
    grid = np.zeros((10, 10))
    grid[9, 9] = 1.0
    region = _grid_table(grid).top_k_region(3)  # (9, 9), then the first zeros by index
    assert region.cells == ((9, 9), (0, 0), (1, 0))
    assert (region.u0, region.v0, region.u1, region.v1) == pytest.approx((0.0, 0.0, 1.0, 1.0))


@pytest.mark.parametrize("k", [0, 101, 2.5])
def test_top_k_out_of_range_is_a_config_error(k):
    with pytest.raises(ConfigError, match="top_k"):
        ScoutQTable(np.zeros((100, 5))).top_k_region(k)


# -- the same files through the real CLI: `aqr-fly package --qtable BAD.json` ---------

CLI_CASES = {
    "9x10 table": "values: 90 rows, but grid 10x10 needs 100",
    "NaN": "values[3][2]: not a finite number",
    "Infinity": "values[7][0]: not a finite number",
    "unknown version": "version: unknown version 2",
    "wrong format": "format: expected 'aqr-field/scout-qtable'",
    "action names": "actions: expected",
    "string in values": "values[5][1]: expected a number, got a string",
    "truncated JSON": "not valid JSON",
    "empty file": "empty file",
}


@pytest.fixture(scope="module")
def capture_weights(tmp_path_factory):
    from aqr_field.policy.capture_net import LAYER_NAMES

    rng = np.random.default_rng(0)
    sizes = (10, 64, 32, 5)
    arrays = {}
    for name, n_in, n_out in zip(LAYER_NAMES, sizes[:-1], sizes[1:], strict=True):
        arrays[f"{name}.weight"] = rng.normal(0, 0.1, (n_out, n_in)).astype(np.float32)
        arrays[f"{name}.bias"] = np.zeros(n_out, dtype=np.float32)
    path = tmp_path_factory.mktemp("weights") / "capture.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("name", sorted(CLI_CASES))
def test_malformed_qtable_through_aqr_fly_package(tmp_path, capsys, capture_weights, name):
    from aqr_field.cli import main

    bad = tmp_path / "qtable.json"
    if name == "truncated JSON":
        bad.write_text(ScoutQTable(trained_like()).to_json()[:1500])
    elif name == "empty file":
        bad.write_bytes(b"")
    else:
        bad.write_text(json.dumps(BAD_DOCUMENTS[name][0]()))
    out = tmp_path / "policy.aqrpkg"
    rc = main(["package", "--qtable", str(bad), "--capture", str(capture_weights),
               "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"error: {bad}: "), err
    assert CLI_CASES[name] in err
    assert "Traceback" not in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["qtable.json"]


def test_good_qtable_through_aqr_fly_package(tmp_path, capture_weights):
    from aqr_field.cli import main
    from aqr_field.policy.package import load_package

    good = tmp_path / "qtable.json"
    ScoutQTable(trained_like(), metadata=META).save(good)
    out = tmp_path / "policy.aqrpkg"
    rc = main(["package", "--qtable", str(good), "--capture", str(capture_weights),
               "--out", str(out)])  # fmt: skip
    assert rc == 0
    assert np.array_equal(load_package(out).qtable.values, ScoutQTable.load(good).values)


@pytest.mark.parametrize("value", [1e308, -1e308, 1.0000001e6])
def test_values_past_the_documented_bound_are_refused(value):
    from aqr_field.policy.qtable import MAX_ABS_VALUE

    values = np.zeros((100, 5))
    values[7, 3] = value
    with pytest.raises(PolicyError, match=r"values\[7\]\[3\]: .* beyond the \+-1e\+06"):
        ScoutQTable(values)
    values[7, 3] = MAX_ABS_VALUE  # the bound itself is a table's own business
    assert ScoutQTable(values).values[7, 3] == MAX_ABS_VALUE
