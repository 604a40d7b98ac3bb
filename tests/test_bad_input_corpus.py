"""A corpus of bad input (missions, Q-tables, packages, datasets, run folders, flags).

Every case must give one line on stderr (``dataset check``: its problem lines and their
count), exit status 2, no traceback, and write nothing at all: the whole case folder and
the working directory are compared before and after. Cases run in-process through
``aqr_field.cli.main`` (a traceback there is an exception escaping ``main``), each under
a timeout and a traced-memory ceiling; a few run as real ``aqr-fly`` processes under an
address-space limit for the exit-status and traceback contract.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import json
import os
import resource
import shutil
import subprocess
import sys
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from exec_support import write_small_mission
from PIL import Image
from test_detector import constant_model

from aqr_field.cli import main
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.field.camera import Box
from aqr_field.flight.journal import read_journal

ROOT = Path(__file__).resolve().parents[1]
DEMO_PKG = ROOT / "policies" / "demo.aqrpkg"
DEMO = yaml.safe_load((ROOT / "missions" / "demo.yaml").read_text())
DEMO["policy"] = str(DEMO_PKG)
DEMO["scout"]["detector"] = "oracle"  # the shipped package holds no detector model
MAX_TRACED_BYTES = 256 << 20  # a bad input must not cost more than this to refuse

Setup = Callable[[Path], list[str]]
CASES: list[tuple[str, Setup, str]] = []  # (id, writes inputs and returns argv, text in error)


def case(name: str, needle: str) -> Callable[[Setup], Setup]:
    def add(fn: Setup) -> Setup:
        CASES.append((name, fn, needle))
        return fn

    return add


def add(name: str, needle: str, fn: Setup) -> None:
    CASES.append((name, fn, needle))


# ------------------------------------------------------------------------ missions
def _mission(tmp: Path, data: object, name: str = "m.yaml") -> Path:
    path = tmp / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return path


def _edited(path: str, value: object) -> Callable[[Path], list[str]]:
    def setup(tmp: Path) -> list[str]:
        data = copy.deepcopy(DEMO)
        *parents, last = path.split(".")
        node = data
        for key in parents:
            node = node.setdefault(key, {})
        node[last] = value
        return ["check", str(_mission(tmp, data))]

    return setup


NUMERIC_FIELDS = [
    "altitudes.scout_m", "altitudes.capture_m", "speeds.cruise_m_s", "speeds.capture_m_s",
    "speeds.climb_m_s", "grid.cols", "grid.rows", "capture_grid.cols", "scout.steps",
    "capture.steps", "capture.top_k", "orbit.radius_m", "orbit.azimuths", "geofence.max_alt_m",
    "geofence.margin_m", "battery.reserve_frac", "battery.capacity_min",
    "safety.link_loss_timeout_s", "safety.command_retries", "sim.seed", "sim.wind.mean_m_s",
    "sim.wind.direction_deg", "sim.gps.sigma_m", "field.ground_alt_amsl_m",
]
for _field in NUMERIC_FIELDS:
    for _label, _value in (("text", "abc"), ("nan", float("nan")), ("huge", 1e12),
                           ("very-negative", -1e9)):
        if (_field, _label) == ("geofence.max_alt_m", "huge"):
            continue  # a high fence is harmless: safety.ceiling_agl_m caps every altitude
        add(f"mission-{_field}-{_label}", _field.split(".")[-1], _edited(_field, _value))


def _raw(name: str, text: str | bytes, needle: str) -> None:
    def setup(tmp: Path) -> list[str]:
        path = tmp / "m.yaml"
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(text)
        return ["check", str(path)]

    add(name, needle, setup)


DEMO_TEXT = yaml.safe_dump(DEMO, sort_keys=False)
_raw("mission-empty", "", "the file is empty")
_raw("mission-list", "- a\n- b\n", "got a list")
_raw("mission-scalar", "42\n", "got a number")
_raw("mission-syntax", "name: [unclosed\n", "YAML syntax error")
_raw("mission-tabs", "name: x\n\tfield: 1\n", "YAML syntax error")
_raw("mission-duplicate-key", DEMO_TEXT + "name: again\n", "duplicate key 'name'")
_raw("mission-binary", b"\xff\xfe\x00\x01garbage", "not UTF-8")
_raw("mission-too-big", DEMO_TEXT + "#" * (2 << 20) + "\n", "byte limit")
_raw("mission-unknown-key", DEMO_TEXT + "scout_alt: 3\n", "unknown key")
_raw("mission-yaml-python-tag", "name: !!python/object:os.system x\n", "YAML syntax error")
_raw("mission-deep-list", "name: " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply")
_raw("mission-deep-mapping", "name: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n",
     "nested too deeply")
add("mission-unknown-nested-key", "did you mean", _edited("altitudes.scout", 3))
add("mission-missing", "no such mission file", lambda tmp: ["check", str(tmp / "nope.yaml")])
add("mission-folder", "is a folder", lambda tmp: ["check", str(tmp)])
add("mission-dev-zero", "not a regular file", lambda tmp: ["check", "/dev/zero"])


@case("mission-fifo", "not a regular file")
def _(tmp: Path) -> list[str]:
    os.mkfifo(tmp / "m.yaml")
    return ["check", str(tmp / "m.yaml")]


B = DEMO["field"]["bounds"]


def _fence(d: float = 0.0005) -> list[list[float]]:
    return [[B["lat_min"] - d, B["lon_min"] - d], [B["lat_min"] - d, B["lon_max"] + d],
            [B["lat_max"] + d, B["lon_max"] + d], [B["lat_max"] + d, B["lon_min"] - d]]


def _polygon(polygon: object) -> Setup:
    return _edited("geofence", {"max_alt_m": 40, "polygon": polygon})


_f = _fence()
_mid = [(B["lat_min"] + B["lat_max"]) / 2, (B["lon_min"] + B["lon_max"]) / 2]
add("fence-repeated-vertex", "the same point", _polygon([_f[0], _f[1], _f[1], _f[2], _f[3]]))
add("fence-bowtie", "edges cross each other", _polygon([_f[0], _f[2], _f[1], _f[3]]))
add("fence-notch", "does not contain the field",
    _polygon([_f[0], _f[1], _f[2], [_f[2][0], _mid[1] + 1e-4], _mid, [_f[3][0], _mid[1] - 1e-4],
              _f[3]]))
add("fence-flat", "geofence.polygon", _polygon([[B["lat_min"], B["lon_min"]], _mid,
                                                 [B["lat_max"], B["lon_max"]]]))
add("fence-two-vertices", "at least 3", _polygon(_f[:2]))
add("fence-three-numbers", "a vertex is [lat, lon]", _polygon([[*_f[0], 1.0], _f[1], _f[2]]))
add("fence-out-of-range", "out of range", _polygon([[-200, 0], _f[1], _f[2]]))
add("fence-misses-field", "does not contain the field", _polygon(_fence(-0.0002)))
add("fence-string-vertex", "geofence.polygon[0]", _polygon(["a", _f[1], _f[2]]))
add("fence-and-margin", "not both",
    _edited("geofence", {"max_alt_m": 40, "margin_m": 5, "polygon": _f}))
add("fence-too-tight-for-orbits", "orbits (1.2 m",
    _edited("geofence", {"max_alt_m": 40, "margin_m": 0.5}))
add("fence-below-scout", "above the geofence ceiling", _edited("geofence.max_alt_m", 10))

_VEH = DEMO["vehicles"]
add("vehicle-backend", "vehicles[1].backend", _edited("vehicles", [_VEH[0], {**_VEH[1],
                                                                             "backend": "px4"}]))
add("vehicle-udp-url", "deprecated", _edited("vehicles", [
    _VEH[0], {**_VEH[1], "backend": "mavsdk", "connection": "udp://:14540"}]))
add("vehicle-no-connection", "required for backend mavsdk",
    _edited("vehicles", [_VEH[0], {**_VEH[1], "backend": "mavsdk"}]))
add("vehicle-duplicate-name", "already the name", _edited("vehicles", [_VEH[0], {
    **_VEH[1], "name": _VEH[0]["name"]}]))
add("vehicle-two-scouts", "already flies the scout role",
    _edited("vehicles", [_VEH[0], {**_VEH[1], "role": "scout"}]))
add("vehicle-empty", "vehicles", _edited("vehicles", []))
add("vehicle-bad-name", "vehicles[0].name", _edited("vehicles", [{**_VEH[0], "name": "a b"},
                                                                _VEH[1]]))
add("vehicle-port", "out of range", _edited("vehicles", [_VEH[0], {
    **_VEH[1], "backend": "mavsdk", "connection": "udpin://0.0.0.0:99999"}]))

add("policy-missing-file", "does not exist", lambda tmp: ["check", str(_mission(
    tmp, {**DEMO, "policy": "gone.aqrpkg"}))])
add("policy-none", "needs a policy package", lambda tmp: ["check", str(_mission(
    tmp, {k: v for k, v in DEMO.items() if k != "policy"}))])
add("policy-folder", "is a folder", lambda tmp: ["check", str(_mission(
    tmp, {**DEMO, "policy": str(tmp)}))])
add("policy-dev-zero", "not a regular file", lambda tmp: ["check", str(_mission(
    tmp, {**DEMO, "policy": "/dev/zero"}))])


@case("policy-fifo", "not a regular file")
def _(tmp: Path) -> list[str]:
    os.mkfifo(tmp / "p.aqrpkg")
    return ["check", str(_mission(tmp, {**DEMO, "policy": str(tmp / "p.aqrpkg")}))]


@case("policy-grid-mismatch", "the Q-table is 10x10")
def _(tmp: Path) -> list[str]:
    return ["check", str(_mission(tmp, {**DEMO, "grid": {"cols": 5, "rows": 5},
                                       "capture": {"steps": 50, "top_k": 5}}))]


# ------------------------------------------------------------------------ Q-tables
GOOD_Q = {
    "format": "aqr-field/scout-qtable", "version": 1, "grid": {"cols": 5, "rows": 5},
    "actions": ["N", "S", "E", "W", "INSPECT"], "values": [[0.0] * 5 for _ in range(25)],
}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """A good capture network and package, outside every case's folder."""
    folder = tmp_path_factory.mktemp("good")
    write_small_mission(folder)
    # every command module imported and a mission checked once, before memory is traced
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["check", str(folder / "mission.yaml")]) == 0
    return folder


def _qtable(name: str, doc: object, needle: str) -> None:
    def setup(tmp: Path) -> list[str]:
        q = tmp / "q.json"
        q.write_text(doc if isinstance(doc, str) else json.dumps(doc))
        return ["package", "--qtable", str(q), "--capture", "{good}/c.npz",
                "--out", str(tmp / "out" / "p.aqrpkg")]

    add(name, needle, setup)


def _q(**changes) -> dict:
    doc = copy.deepcopy(GOOD_Q)
    doc.update(changes)
    return doc


def _q_value(value: object) -> dict:
    doc = copy.deepcopy(GOOD_Q)
    doc["values"][3][2] = value
    return doc


_qtable("qtable-not-json", "{nope", "not valid JSON")
_qtable("qtable-list", "[]", "expected a JSON object")
_qtable("qtable-format", _q(format="other"), "format")
_qtable("qtable-version", _q(version=2), "unknown version")
_qtable("qtable-version-text", _q(version="1"), "version")
_qtable("qtable-grid-zero", _q(grid={"cols": 0, "rows": 5}), "grid.cols")
_qtable("qtable-actions", _q(actions=["N", "S", "E", "W"]), "actions")
_qtable("qtable-rows", _q(values=[[0.0] * 5] * 24), "values: 24 rows")
_qtable("qtable-short-row", _q(values=[[0.0] * 4] * 25), "values[0]")
_qtable("qtable-text-value", _q_value("x"), "values[3][2]")
_qtable("qtable-bool-value", _q_value(True), "values[3][2]")
_qtable("qtable-1e308", _q_value(1e308), "values[3][2]")
_qtable("qtable-minus-1e308", _q_value(-1e308), "values[3][2]")
_qtable("qtable-2e6", _q_value(2e6), "beyond the +-1e+06")
_qtable("qtable-nan", json.dumps(GOOD_Q).replace("0.0", "NaN", 1), "not a finite number")
_qtable("qtable-infinity", json.dumps(GOOD_Q).replace("0.0", "Infinity", 1), "not a finite")
_qtable("qtable-duplicate-key", '{"format": 1, "format": 2}', "format")
_qtable("qtable-deep", "[" * 100_000 + "]" * 100_000, "JSON")
_qtable("qtable-missing-values", {k: v for k, v in GOOD_Q.items() if k != "values"},
        "values: missing")
add("qtable-missing-file", "cannot read", lambda tmp: [
    "package", "--qtable", str(tmp / "no.json"), "--capture", "{good}/c.npz",
    "--out", str(tmp / "out" / "p.aqrpkg")])
add("qtable-dev-zero", "not a regular file", lambda tmp: [
    "package", "--qtable", "/dev/zero", "--capture", "{good}/c.npz",
    "--out", str(tmp / "out" / "p.aqrpkg")])


@case("qtable-fifo", "not a regular file")
def _(tmp: Path) -> list[str]:
    os.mkfifo(tmp / "q.json")
    return ["package", "--qtable", str(tmp / "q.json"), "--capture", "{good}/c.npz",
            "--out", str(tmp / "out" / "p.aqrpkg")]


# ------------------------------------------------------------------------ packages
def _members(raw: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(raw)) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def _zip(members: dict[str, bytes]) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return out.getvalue()


def _repacked(qtable_doc: dict) -> Callable[[bytes], bytes]:
    """The package with its Q-table replaced and the manifest's checksums redone."""
    return _member_replaced("qtable.json", json.dumps(qtable_doc).encode())


def _member_replaced(name: str, data: bytes) -> Callable[[bytes], bytes]:
    """The package with member ``name`` replaced and the manifest's checksums redone."""

    def edit(raw: bytes) -> bytes:
        members = _members(raw)
        manifest = json.loads(members["manifest.json"])
        manifest["members"][name] = {"sha256": hashlib.sha256(data).hexdigest(),
                                     "size": len(data)}
        members[name] = data
        members["manifest.json"] = json.dumps(manifest).encode()
        return _zip(members)

    return edit


def _package(name: str, edit: Callable[[bytes], bytes], needle: str, *extra: str) -> None:
    def setup(tmp: Path) -> list[str]:
        pkg = tmp / "p.aqrpkg"
        pkg.write_bytes(edit(DEMO_PKG.read_bytes()))
        return ["inspect", str(pkg), *extra]

    add(name, needle, setup)


def _flip(raw: bytes) -> bytes:
    members = _members(raw)
    q = bytearray(members["qtable.json"])
    q[len(q) // 2] ^= 0x01
    members["qtable.json"] = bytes(q)
    return _zip(members)


_package("pkg-empty", lambda raw: b"", "")
_package("pkg-not-zip", lambda raw: b"hello, not a zip" * 10, "")
_package("pkg-truncated", lambda raw: raw[: len(raw) // 2], "")
_package("pkg-tampered-qtable", _flip, "checksum mismatch")
_package("pkg-extra-member", lambda raw: _zip({**_members(raw), "extra.txt": b"x"}),
         "unexpected member")
_package("pkg-no-manifest", lambda raw: _zip({k: v for k, v in _members(raw).items()
                                              if k != "manifest.json"}), "missing member")
_package("pkg-zip-slip", lambda raw: _zip({**_members(raw), "../evil.txt": b"x"}), "")
_package("pkg-pickle", lambda raw: _zip({**_members(raw), "weights.pt": b"\x80\x04"}), "pickle")
_package("pkg-manifest-not-json", lambda raw: _zip({**_members(raw), "manifest.json": b"{"}),
         "manifest")
_package("pkg-qtable-1e308", _repacked({**GOOD_Q, "grid": {"cols": 10, "rows": 10},
                                        "values": [[1e308] * 5] * 100}), "values[0][0]")
_package("pkg-qtable-2e6", _repacked({**GOOD_Q, "grid": {"cols": 10, "rows": 10},
                                      "values": [[2e6] * 5] * 100}), "beyond the")
_package("pkg-top-k-zero", lambda raw: raw, "--top-k", "--top-k", "0")
_package("pkg-top-k-huge", lambda raw: raw, "--top-k", "--top-k", "101")
_package("pkg-public-key-missing", lambda raw: raw, "cannot read", "--public-key", "/nonexist")
add("pkg-missing", "cannot read", lambda tmp: ["inspect", str(tmp / "none.aqrpkg")])
add("pkg-folder", "is a folder", lambda tmp: ["inspect", str(tmp)])
add("pkg-dev-zero", "not a regular file", lambda tmp: ["inspect", "/dev/zero"])


@case("pkg-fifo", "not a regular file")
def _(tmp: Path) -> list[str]:
    os.mkfifo(tmp / "p.aqrpkg")
    return ["inspect", str(tmp / "p.aqrpkg")]


@case("pkg-png-in-missing-folder", "")
def _(tmp: Path) -> list[str]:
    return ["inspect", str(DEMO_PKG), "--png", str(tmp / "no" / "such" / "x.png") + "/"]


def _detector_flown(name: str, model: Callable[[], bytes], needle: str) -> None:
    """``check`` of the demo with its package's detector replaced (checksums redone)."""

    def setup(tmp: Path) -> list[str]:
        onnx_member = _members(DEMO_PKG.read_bytes())["detector.onnx"]
        pkg = _bytes(tmp, "p.aqrpkg", _member_replaced("detector.onnx", model(onnx_member))(
            DEMO_PKG.read_bytes()))
        scout = {**DEMO["scout"], "detector": "model"}
        return ["check", str(_mission(tmp, {**DEMO, "policy": str(pkg), "scout": scout}))]

    add(f"pkg-detector-{name}", needle, setup)


# the error named "model bytes", not the package and member to fix
_detector_flown("truncated", lambda m: m[: len(m) // 2], "p.aqrpkg: detector.onnx: not a readable")
_detector_flown("text", lambda m: b"not a model", "p.aqrpkg: detector.onnx: not a readable")
_detector_flown("other-output", lambda m: constant_model(np.zeros((1, 10), np.float32)),
                "p.aqrpkg: detector.onnx: output shape [1, 10]")
_detector_flown("no-positive-class", lambda m: constant_model(
    np.zeros((1, 6, 20), np.float32), names={0: "cat", 1: "dog"}), "no class means diseased")


add("package-no-inputs", "give --from-run", lambda tmp: [
    "package", "--out", str(tmp / "out" / "p.aqrpkg")])
add("package-from-missing-run", "is missing", lambda tmp: [
    "package", "--from-run", str(tmp / "run"), "--out", str(tmp / "out" / "p.aqrpkg")])
add("package-epsilon-nan", "--epsilon", lambda tmp: [
    "package", "--qtable", "{good}/q.json", "--capture", "{good}/c.npz", "--epsilon", "nan",
    "--out", str(tmp / "out" / "p.aqrpkg")])
add("package-wrong-suffix", ".aqrpkg", lambda tmp: [
    "package", "--qtable", "{good}/q.json", "--capture", "{good}/c.npz",
    "--out", str(tmp / "out" / "p.zip")])
add("package-capture-dev-zero", "not a regular file", lambda tmp: [
    "package", "--qtable", "{good}/q.json", "--capture", "/dev/zero",
    "--out", str(tmp / "out" / "p.aqrpkg")])
add("package-capture-pickle", "pickle", lambda tmp: [
    "package", "--qtable", "{good}/q.json", "--capture", str(_bytes(tmp, "w.pt", b"\x80\x04")),
    "--out", str(tmp / "out" / "p.aqrpkg")])
add("package-sign-with-qtable", "Ed25519", lambda tmp: [
    "package", "--qtable", "{good}/q.json", "--capture", "{good}/c.npz", "--sign",
    "{good}/q.json", "--out", str(tmp / "out" / "p.aqrpkg")])


@case("package-existing-out", "already exists")
def _(tmp: Path) -> list[str]:
    (tmp / "p.aqrpkg").write_bytes(b"keep me")
    return ["package", "--qtable", "{good}/q.json", "--capture", "{good}/c.npz",
            "--out", str(tmp / "p.aqrpkg")]


def _bytes(tmp: Path, name: str, data: bytes) -> Path:
    (tmp / name).write_bytes(data)
    return tmp / name


# ------------------------------------------------------------------------ datasets
def _dataset(tmp: Path, frames: int = 4) -> Path:
    root = tmp / "ds"
    image = np.full((40, 64, 3), 90, np.uint8)
    with DatasetWriter(root, seed=0, val_frac=0.5) as writer:
        for k in range(frames):
            boxes = [Box(1, 0.5, 0.5, 0.2, 0.3, plant_id=k, positive=True)]
            writer.write_frame(image, boxes, source="capture", pose={"e": 0}, lat=0.0, lon=0.0,
                               alt_rel=4.0, time_s=float(k), aqr=None, mission="t")
    return root


def _index_edit(edit: Callable[[list[dict], Path], None]) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        root = _dataset(tmp)
        lines = [json.loads(x) for x in (root / "index.jsonl").read_text().splitlines()]
        edit(lines, root)
        (root / "index.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
        return root

    return make


def _set(key: str, value: object) -> Callable[[list[dict], Path], None]:
    def edit(lines: list[dict], root: Path) -> None:
        train = next(r for r in lines if r["split"] == "train")
        train[key] = value

    return edit


def _box0(value: object) -> Callable[[list[dict], Path], None]:
    def edit(lines: list[dict], root: Path) -> None:
        lines[0]["boxes"][0][0] = value

    return edit


def _label_text(text: str) -> Callable[[list[dict], Path], None]:
    def edit(lines: list[dict], root: Path) -> None:
        (root / lines[0]["label"]).write_text(text)

    return edit


def _datasets(name: str, make: Callable[[Path], Path], needle: str,
              commands: tuple[str, ...] = ("check", "stats", "curate", "preview")) -> None:
    for command in commands:
        def setup(tmp: Path, command=command) -> list[str]:
            root = make(tmp)
            out = {"curate": ["--split", "full", "--out", str(tmp / "out")],
                   "preview": ["--out", str(tmp / "out.png")]}.get(command, [])
            return ["dataset", command, str(root), *out]

        add(f"dataset-{name}-{command}", needle, setup)


def _traversal(lines: list[dict], root: Path) -> None:
    train = next(r for r in lines if r["split"] == "train")
    train["image"] = "images/train/../../../escaped.jpg"


def _absolute(lines: list[dict], root: Path) -> None:
    train = next(r for r in lines if r["split"] == "train")
    train["label"] = str((root / train["label"]).resolve())


def _symlink_out(lines: list[dict], root: Path) -> None:
    train = next(r for r in lines if r["split"] == "train")
    target = root.parent / "outside.jpg"
    target.write_bytes((root / train["image"]).read_bytes())
    (root / train["image"]).unlink()
    (root / train["image"]).symlink_to(target)


def _missing_image(lines: list[dict], root: Path) -> None:
    train = next(r for r in lines if r["split"] == "train")
    (root / train["image"]).unlink()


_datasets("string-aqr", _index_edit(_set("aqr", "abc")), "aqr 'abc'")
_datasets("list-frame-id", _index_edit(_set("frame_id", ["a"])), "frame_id ['a']")
_datasets("box-class-text", _index_edit(_box0("a")), "boxes[0]")
_datasets("box-class-9", _index_edit(_box0(9)), "boxes[0]")
_datasets("traversal", _index_edit(_traversal), "is not a path images/")
_datasets("absolute-path", _index_edit(_absolute), "is not a path labels/")
_datasets("split-mismatch", _index_edit(_set("split", "test")), "split 'test'")
_datasets("boxes-not-list", _index_edit(_set("boxes", "none")), "boxes is not a list")
_datasets("not-json", lambda tmp: _append(_dataset(tmp), b"{oops\n"), "is not JSON")
_datasets("no-frame-id", lambda tmp: _append(_dataset(tmp), b'{"a": 1}\n'), "has no frame_id")
_datasets("no-data-yaml", lambda tmp: _unlink(_dataset(tmp), "data.yaml"), "data.yaml")
_datasets("data-yaml-list", lambda tmp: _write(_dataset(tmp), "data.yaml", "- a\n"),
          "expected a mapping")
_datasets("data-yaml-deep", lambda tmp: _write(_dataset(tmp), "data.yaml",
                                              "a: " + "[" * 5000 + "]" * 5000),
          "nested too deeply", ("check",))
_datasets("data-yaml-binary", lambda tmp: _write(_dataset(tmp), "data.yaml", b"\xff\xfe"),
          "data.yaml")
_datasets("missing-folder", lambda tmp: tmp / "nothing-here", "", ("check", "stats", "curate",
                                                                    "preview"))
_datasets("label-class-x", _index_edit(_label_text("x 0.5 0.5 0.2 0.2\n")), "class 'x'",
          ("check",))
_datasets("label-fields", _index_edit(_label_text("1 0.5 0.5\n")), "expected 5 fields",
          ("check",))
_datasets("symlink-out", _index_edit(_symlink_out), "leads outside the dataset", ("curate",))
_datasets("missing-image", _index_edit(_missing_image), "does not exist", ("curate",))
_datasets("names", lambda tmp: _write(_dataset(tmp), "data.yaml", yaml.safe_dump({
    "path": str(tmp / "ds"), "train": "images/train", "val": "images/val",
    "names": {0: "cat"}})), "names", ("curate",))


def _append(root: Path, line: bytes) -> Path:
    with open(root / "index.jsonl", "ab") as f:
        f.write(line)
    return root


def _unlink(root: Path, name: str) -> Path:
    (root / name).unlink()
    return root


def _write(root: Path, name: str, data: str | bytes) -> Path:
    if isinstance(data, bytes):
        (root / name).write_bytes(data)
    else:
        (root / name).write_text(data)
    return root


@case("dataset-huge-label-check", "not read")
def _(tmp: Path) -> list[str]:
    root = _dataset(tmp)
    label = sorted((root / "labels" / "train").iterdir())[0]
    with open(label, "w") as f:  # 3 million bad lines, ~50 MB
        f.write("x 0.5 0.5 0.2 0.2\n" * 3_000_000)
    return ["dataset", "check", str(root)]


def _eval_labels(name: str, text: str, needle: str) -> None:
    """``detector eval`` of a dataset whose val labels are ``text``: scored as truth before."""

    def setup(tmp: Path) -> list[str]:
        root = _dataset(tmp)
        for label in (root / "labels" / "val").iterdir():
            label.write_text(text)
        return ["detector", "eval", str(ROOT / "policies" / "detector.onnx"), str(root)]

    add(f"detector-eval-label-{name}", needle, setup)


_eval_labels("cx-1.5", "1 1.5 0.5 0.2 0.2\n", ":1: cx outside [0, 1]")
_eval_labels("nan", "1 0.5 nan 0.2 0.2\n", ":1: cy outside [0, 1]")
_eval_labels("negative-w", "1 0.5 0.5 0.2 0.2\n2 0.5 0.5 -0.1 0.2\n", ":2: w outside [0, 1]")
_eval_labels("fractional-class", "1.5 0.5 0.5 0.2 0.2\n", "class '1.5' is not an integer")
_eval_labels("off-image", "1 0.95 0.5 0.2 0.2\n", "outside the image")
add("detector-eval-model-dev-zero", "not a regular file", lambda tmp: [
    "detector", "eval", "/dev/zero", str(_dataset(tmp))])


add("dataset-curate-bad-split", "--split", lambda tmp: [
    "dataset", "curate", str(_dataset(tmp)), "--split", "q5", "--out", str(tmp / "out")])
add("dataset-curate-out-exists", "already exists", lambda tmp: [
    "dataset", "curate", str(_dataset(tmp)), "--split", "full", "--out", str(tmp)])
add("dataset-preview-n-zero", "at least 1", lambda tmp: [
    "dataset", "preview", str(_dataset(tmp)), "--out", str(tmp / "x.png"), "-n", "0"])
add("dataset-preview-order", "invalid choice", lambda tmp: [
    "dataset", "preview", str(_dataset(tmp)), "--out", str(tmp / "x.png"), "--order", "worst"])
add("dataset-curate-empty", "no frames to curate", lambda tmp: [
    "dataset", "curate", str(_unlink(_dataset(tmp), "index.jsonl")), "--split", "full",
    "--out", str(tmp / "out")])


# ------------------------------------------------------------ dataset import / export
# one malformed labelling-tool file per format (and per field that can be wrong), for a
# 40 x 30 photo beside it: refused in one line naming the file and field, nothing written
def _photo(tmp: Path) -> None:
    Image.fromarray(np.full((30, 40, 3), 90, np.uint8)).save(tmp / "p.png")


def _voc_text(objects: str, size: str = "<size><width>40</width><height>30</height></size>"
              ) -> str:
    return f"<annotation><filename>p.png</filename>{size}{objects}</annotation>"


def _voc_box(name: str = "dead", xmin: str = "1", ymin: str = "2", xmax: str = "9",
             ymax: str = "9", drop: str = "") -> str:
    fields = {"xmin": xmin, "ymin": ymin, "xmax": xmax, "ymax": ymax}
    inner = "".join(f"<{k}>{v}</{k}>" for k, v in fields.items() if k != drop)
    return f"<object><name>{name}</name><bndbox>{inner}</bndbox></object>"


_COCO = {"images": [{"id": 1, "file_name": "p.png", "width": 40, "height": 30}],
         "categories": [{"id": 1, "name": "dead"}],
         "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 2, 8, 7]}]}
_LS_BOX = {"type": "rectanglelabels", "original_width": 40, "original_height": 30,
           "value": {"x": 10, "y": 10, "width": 20, "height": 20, "rotation": 0,
                     "rectanglelabels": ["dead"]}}


def _coco_edit(edit: Callable[[dict], None]) -> str:
    doc = copy.deepcopy(_COCO)
    edit(doc)
    return json.dumps(doc)


def _ls(box_edit: Callable[[dict], None]) -> str:
    box = copy.deepcopy(_LS_BOX)
    box_edit(box)
    return json.dumps([{"data": {"image": "p.png"}, "annotations": [{"result": [box]}]}])


def _import(name: str, needle: str, filename: str, text: str, *extra: str) -> None:
    def setup(tmp: Path) -> list[str]:
        _photo(tmp)
        (tmp / filename).write_text(text)
        return ["dataset", "import", str(tmp / filename), "--out", str(tmp / "set"), *extra]

    add(f"import-{name}", needle, setup)


_CVAT = ('<annotations><version>1.1</version><image id="0" name="p.png" width="{w}" '
         'height="30"><box label="dead" {box}/></image></annotations>')
_BOMB = ('<?xml version="1.0"?><!DOCTYPE a [<!ENTITY x "xxxxxxxxxxxxxxxxxxxx">'
         '<!ENTITY y "&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;">]>')
_import("voc-no-xmin", "object[0]/bndbox/xmin: missing", "a.xml", _voc_text(_voc_box(
    drop="xmin")))
_import("voc-text-number", "bndbox/ymax: 'nine' is not a number", "a.xml",
        _voc_text(_voc_box(ymax="nine")))
_import("voc-no-area", "has no area", "a.xml", _voc_text(_voc_box(xmin="9")))
_import("voc-outside", "lies outside the 40x30 image", "a.xml",
        _voc_text(_voc_box(xmin="50", xmax="60")))
_import("voc-size-mismatch", "is not the image's 40x30", "a.xml", _voc_text(
    _voc_box(), "<size><width>400</width><height>300</height></size>"))
_import("voc-size-text", "size/width", "a.xml", _voc_text(
    _voc_box(), "<size><width>wide</width><height>30</height></size>"))
_import("voc-no-name", "object[0]/name: missing", "a.xml", _voc_text(
    "<object><bndbox><xmin>1</xmin></bndbox></object>"))
_import("voc-unknown-class", "Alive (1)", "a.xml", _voc_text(_voc_box(name="Alive")))
_import("voc-not-xml", "not well-formed XML", "a.xml", "<annotation><filename>p.png")
_import("voc-wrong-root", "is not <annotation>", "a.xml", "<html/>", "--format", "voc")
_import("voc-entity-bomb", "DTDForbidden", "a.xml",
        _BOMB + "<annotation><filename>&y;</filename></annotation>")
_import("voc-external-entity", "DTDForbidden", "a.xml",
        '<?xml version="1.0"?><!DOCTYPE a [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
        "<annotation><filename>&e;</filename></annotation>")
_import("voc-missing-image", "image 'q.png' not found", "a.xml",
        _voc_text(_voc_box()).replace("p.png", "q.png"))
_import("coco-bbox-short", "annotations[0]/bbox: [1, 2, 8] is not [x, y, width, height]",
        "a.json", _coco_edit(lambda d: d["annotations"][0].update(bbox=[1, 2, 8])))
_import("coco-bbox-text", "annotations[0]/bbox: 'x' is not a number", "a.json",
        _coco_edit(lambda d: d["annotations"][0].update(bbox=["x", 2, 8, 7])))
_import("coco-category", "annotations[0]/category_id: 9 is no category", "a.json",
        _coco_edit(lambda d: d["annotations"][0].update(category_id=9)))
_import("coco-image-id", "annotations[0]/image_id: [1] is no image", "a.json",
        _coco_edit(lambda d: d["annotations"][0].update(image_id=[1])))
_import("coco-images-not-list", "images is not a list", "a.json",
        _coco_edit(lambda d: d.update(images={"id": 1})))
_import("coco-width-negative", "images[0]/width: -40", "a.json",
        _coco_edit(lambda d: d["images"][0].update(width=-40)))
_import("coco-not-json", "not valid JSON", "a.json", '{"images": [')
_import("coco-deep", "nested too deeply", "a.json", "[" * 100_000, "--format", "coco")
_import("cvat-no-xtl", "box[0]: attribute xtl missing", "a.xml",
        _CVAT.format(w="40", box='ytl="1" xbr="9" ybr="9"'))
_import("cvat-width-text", "image[0]/width: 'forty'", "a.xml",
        _CVAT.format(w="forty", box='xtl="1" ytl="1" xbr="9" ybr="9"'))
_import("cvat-nan", "box[0]/xbr: 'nan' is not a finite number", "a.xml",
        _CVAT.format(w="40", box='xtl="1" ytl="1" xbr="nan" ybr="9"'))
_import("labelstudio-rotated", "value/rotation: 30 deg", "a.json",
        _ls(lambda b: b["value"].update(rotation=30)))
_import("labelstudio-two-labels", "value/rectanglelabels: ['dead', 'rust'] is not one label",
        "a.json", _ls(lambda b: b["value"].update(rectanglelabels=["dead", "rust"])))
_import("labelstudio-no-width", "result[0]/original_width: None", "a.json",
        _ls(lambda b: b.pop("original_width")))
_import("labelstudio-x-text", "value/x: 'left' is not a number", "a.json",
        _ls(lambda b: b["value"].update(x="left")))
_import("labelstudio-not-tasks", "not a list of Label Studio tasks", "a.json", "3",
        "--format", "labelstudio")
_import("csv-no-label-column", "lacks label", "a.csv", "image,xmin,ymin,xmax,ymax\n")
_import("csv-text-number", "a.csv:2: ymin: 'top' is not a number", "a.csv",
        "image,xmin,ymin,xmax,ymax,label\np.png,1,top,9,9,dead\n")
_import("csv-short-row", "a.csv:2: expected 6 fields", "a.csv",
        "image,xmin,ymin,xmax,ymax,label\np.png,1,2,9\n")
add("import-csv-binary", "not UTF-8 text", lambda tmp: [
    "dataset", "import", str(_write(tmp, "a.csv", b"\xff\xfe\x00") / "a.csv"), "--out",
    str(tmp / "set")])


def _yolo_folder(tmp: Path, names: str | None, label: str) -> list[str]:
    (tmp / "y" / "images").mkdir(parents=True)
    (tmp / "y" / "labels").mkdir()
    Image.fromarray(np.full((30, 40, 3), 90, np.uint8)).save(tmp / "y" / "images" / "p.png")
    (tmp / "y" / "labels" / "p.txt").write_text(label)
    if names is not None:
        (tmp / "y" / "data.yaml").write_text(names)
    return ["dataset", "import", str(tmp / "y"), "--out", str(tmp / "set"), "--format", "yolo"]


add("import-yolo-fields", "p.txt:1: expected 5 fields", lambda tmp: _yolo_folder(
    tmp, "names: [dead]\n", "0 0.5 0.5\n"))
add("import-yolo-class", "p.txt:1: class 3 is not one of 0..0", lambda tmp: _yolo_folder(
    tmp, "names: [dead]\n", "3 0.5 0.5 0.2 0.2\n"))
add("import-yolo-no-names", "no data.yaml, classes.txt or obj.names", lambda tmp: _yolo_folder(
    tmp, None, "0 0.5 0.5 0.2 0.2\n"))
add("import-yolo-names-text", "names 'dead' is not a list", lambda tmp: _yolo_folder(
    tmp, "names: dead\n", "0 0.5 0.5 0.2 0.2\n"))


@case("import-bad-file-into-a-dataset", "bndbox/xmin: missing")
def _(tmp: Path) -> list[str]:
    root = _dataset(tmp)
    _photo(tmp)
    (tmp / "a.xml").write_text(_voc_text(_voc_box(drop="xmin")))
    return ["dataset", "import", str(tmp / "a.xml"), "--out", str(root)]


@case("import-out-is-a-file", "exists and is not a dataset folder")
def _(tmp: Path) -> list[str]:
    _photo(tmp)
    (tmp / "a.xml").write_text(_voc_text(_voc_box()))
    (tmp / "notes.txt").write_text("mine")
    return ["dataset", "import", str(tmp / "a.xml"), "--out", str(tmp / "notes.txt")]


add("import-dev-zero", "not a regular file", lambda tmp: [
    "dataset", "import", "/dev/zero", "--format", "coco", "--out", str(tmp / "set")])
add("import-no-such-file", "no such file or folder", lambda tmp: [
    "dataset", "import", str(tmp / "none.xml"), "--out", str(tmp / "set")])
add("import-unknown-suffix", "cannot tell the format", lambda tmp: [
    "dataset", "import", str(_write(tmp, "a.txt", "x") / "a.txt"), "--out", str(tmp / "set")])
add("import-tile-small", "WxH", lambda tmp: [
    "dataset", "import", str(tmp / "a.xml"), "--out", str(tmp / "set"), "--tile", "10x10"])
add("import-map-bad", "NAME=healthy|diseased|dead", lambda tmp: [
    "dataset", "import", str(tmp / "a.xml"), "--out", str(tmp / "set"), "--map", "Alive=sick"])
add("export-bad-format", "invalid choice", lambda tmp: [
    "dataset", "export", str(_dataset(tmp)), "--format", "pascal", "--out", str(tmp / "o")])
add("export-no-index", "no index.jsonl", lambda tmp: [
    "dataset", "export", str(tmp), "--format", "coco", "--out", str(tmp / "o")])
add("export-model-dev-zero", "not a readable ONNX model", lambda tmp: [
    "dataset", "export", str(_dataset(tmp)), "--format", "cvat", "--out", str(tmp / "o"),
    "--model", "/dev/zero"])
add("export-out-exists", "already exists", lambda tmp: [
    "dataset", "export", str(_dataset(tmp)), "--format", "cvat", "--out", str(tmp)])


# ------------------------------------------------------------------------ run folders
def _run_folder(tmp: Path, events: list[object]) -> list[str]:
    mission = write_small_mission(tmp / "m")
    run = tmp / "run"
    run.mkdir()
    (run / "mission.yaml").write_bytes(mission.read_bytes())
    (run / "journal.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    return ["rehearse", str(mission), "--resume", str(run), "--no-images", "--no-report"]


START = {"ev": "run_start", "mission": "small", "time_s": 0.0}
_RESUMES = {
    "index-text": ([START, {"ev": "scout_step", "index": "abc"}], "event 2 (scout_step)"),
    "index-inf": ([START, {"ev": "scout_step", "index": 1e999}], "event 2 (scout_step)"),
    "no-sub-cell": ([START, {"ev": "capture_step", "step": 0}], "'sub_cell' missing"),
    "sub-cell-short": ([START, {"ev": "capture_step", "step": 0, "sub_cell": [1]}], "event 2"),
    "event-list": ([START, [1, 2]], "event 2 is not an object"),
    "event-no-name": ([START, {"index": 1}], "event 2 is not an object"),
    "detection-text": ([START, {"ev": "detection", "plants": ["a"]}], "event 2 (detection)"),
    "orbit-none": ([START, {"ev": "orbit_done", "plant": None}], "event 2 (orbit_done)"),
    "finished": ([START, {"ev": "run_end"}], "already finished"),
    "other-mission": ([{**START, "mission": "other"}], "is a run of mission 'other'"),
}
for _name, (_events, _needle) in _RESUMES.items():
    add(f"resume-{_name}", _needle, lambda tmp, ev=_events: _run_folder(tmp, ev))


@case("resume-no-journal", "nothing to resume")
def _(tmp: Path) -> list[str]:
    mission = write_small_mission(tmp / "m")
    (tmp / "run").mkdir()
    return ["rehearse", str(mission), "--resume", str(tmp / "run")]


@case("resume-and-force", "pick one")
def _(tmp: Path) -> list[str]:
    return [*_run_folder(tmp, [START]), "--force"]


@case("out-exists", "run folder exists")
def _(tmp: Path) -> list[str]:
    mission = write_small_mission(tmp / "m")
    (tmp / "run").mkdir()
    (tmp / "run" / "keep.txt").write_text("mine")
    return ["rehearse", str(mission), "--out", str(tmp / "run")]


@case("force-not-a-run", "not a run folder")
def _(tmp: Path) -> list[str]:
    mission = write_small_mission(tmp / "m")
    (tmp / "thesis").mkdir()
    (tmp / "thesis" / "ch1.tex").write_text("mine")
    return ["rehearse", str(mission), "--out", str(tmp / "thesis"), "--force"]


add("report-missing", "", lambda tmp: ["report", str(tmp / "nothing")])


# ------------------------------------------------------------------------ flags
def _rehearse(*flags: str) -> Setup:
    return lambda tmp: ["rehearse", str(write_small_mission(tmp / "m")), *flags]


for _name, _flags, _needle in [
    ("wind-nan", ("--wind", "nan"), "--wind"),
    ("wind-99", ("--wind", "99"), "--wind"),
    ("gps-negative", ("--gps-sigma", "-1"), "--gps-sigma"),
    ("seed-negative", ("--seed", "-1"), "--seed"),
    ("seed-text", ("--seed", "x"), "--seed"),
    ("fault-bogus", ("--fault", "bogus"), "not a fault spec"),
    ("fault-time-text", ("--fault", "gps-jump@x"), "not a fault spec"),
    ("fault-command", ("--fault", "reject:fly"), "command must be one of"),
    ("fault-vehicle", ("--fault", "gust@3:nobody"), "no vehicle 'nobody'"),
    ("image-size-small", ("--image-size", "10x10"), "--image-size"),
    ("image-size-text", ("--image-size", "big"), "--image-size"),
    ("speed-with-sim", ("--speed", "4"), "--speed"),
    ("route-unknown", ("--route", "spiral"), "invalid choice"),
    ("backend-unknown", ("--backend", "gazebo"), "invalid choice"),
]:
    add(f"rehearse-{_name}", _needle, _rehearse(*_flags))

for _name, _argv, _needle in [
    ("mistyped-check", ["chek", "missions/demo.yaml"], "did you mean 'check'"),
    ("mistyped-rehearse", ["rehears", "missions/demo.yaml"], "did you mean 'rehearse'"),
    ("unknown-word", ["frobnicate"], "not a command or a mission file"),
    ("check-no-mission", ["check"], "required"),
    ("check-extra-arg", ["check", "missions/demo.yaml", "extra"], "unrecognized arguments"),
    ("check-orbits-negative", ["check", "missions/demo.yaml", "--orbits", "-1"], "--orbits"),
    ("dataset-mistyped", ["dataset", "chek", "x"], "did you mean 'check'"),
    ("dataset-no-action", ["dataset"], "required"),
    ("sim-serve-seed", ["sim", "serve", "--seed", "-1"], "--seed"),
    ("sim-serve-wind-from-nan", ["sim", "serve", "--wind-from", "nan"], "--wind-from"),
    ("sim-serve-wind-from-400", ["sim", "serve", "--wind-from", "400"], "--wind-from"),
    ("sim-serve-param-nan", ["sim", "serve", "--param", "MIS_TAKEOFF_ALT=nan"], "finite"),
    ("sim-serve-param-inf", ["sim", "serve", "--param", "COM_DL_LOSS_T=inf"], "finite"),
    ("sim-serve-param-range", ["sim", "serve", "--param", "COM_DL_LOSS_T=1e6"], "outside 1..300"),
    ("sim-serve-param-unknown", ["sim", "serve", "--param", "NOPE=1"], "unknown parameter"),
    ("sim-serve-param-form", ["sim", "serve", "--param", "MIS_TAKEOFF_ALT"], "expected a number"),
    ("sim-serve-port", ["sim", "serve", "--port", "0"], "--port"),
    ("sim-serve-count", ["sim", "serve", "--count", "99"], "--count"),
    ("sim-serve-fault-nan", ["sim", "serve", "--link-loss", "nan:3"], "finite"),
    ("sim-serve-deny", ["sim", "serve", "--deny", "fly", "--duration", "0"], "--deny"),
    ("sim-serve-host", ["sim", "serve", "--host", "not a host", "--duration", "0"], "--host"),
    ("sim-serve-sysid-count", ["sim", "serve", "--sysid", "250", "--count", "8", "--duration",
                               "0"], "system ids end at 254"),
    ("sim-serve-port-count", ["sim", "serve", "--port", "65530", "--count", "8", "--duration",
                              "0"], "UDP ports end at 65535"),
    ("train-episodes", ["train", "--episodes", "0", "--out", "{tmp}/t"], "--episodes"),
    ("train-config-missing", ["train", "--config", "{tmp}/none.yaml", "--out", "{tmp}/t"],
     "not found"),
    ("train-config-dev-zero", ["train", "--config", "/dev/zero", "--out", "{tmp}/t"],
     "not a regular file"),
    ("inspect-mistyped-flag", ["inspect", str(DEMO_PKG), "--jsn"], "unrecognized arguments"),
    ("keygen-no-out", ["keygen"], "required"),
]:
    add(f"flag-{_name}", _needle, lambda tmp, argv=_argv: [a.replace("{tmp}", str(tmp))
                                                           for a in argv])


# ------------------------------------------------------------------------ sweeps, configs, maps
DEEP_YAML = "a: " + "[" * 5000 + "]" * 5000 + "\n"
DEEP_JSON = "[" * 100_000 + "]" * 100_000


def _sweep(name: str, text: str | None, needle: str) -> None:
    def setup(tmp: Path) -> list[str]:
        path = Path("/dev/zero") if text is None else _bytes(tmp, "s.yaml", text.encode())
        return ["sweep", str(path), "--out", str(tmp / "out")]

    add(f"sweep-{name}", needle, setup)


_sweep("dev-zero", None, "not a regular file")
_sweep("deep", DEEP_YAML, "nested too deeply")
add("sweep-folder", "is a folder", lambda tmp: ["sweep", str(tmp), "--out", str(tmp / "out")])


SWAPPED_MAP = {"type": "FeatureCollection", "features": [{  # [lat, lon], not [lon, lat]
    "type": "Feature", "properties": {"status": "dead"},
    "geometry": {"type": "Point", "coordinates": [-20.5398, -47.4008]}}]}


def _config(name: str, file: str, text: str, needle: str, with_mission: bool = False) -> None:
    def setup(tmp: Path) -> list[str]:
        (tmp / "deep.geojson").write_text(DEEP_JSON)
        (tmp / "swapped.geojson").write_text(json.dumps(SWAPPED_MAP))
        mission = ["--mission", str(write_small_mission(tmp / "m"))] if with_mission else []
        return ["train", "--config", str(_bytes(tmp, file, text.encode())), *mission,
                "--out", str(tmp / "out"), "--episodes", "1"]

    add(f"config-{name}", needle, setup)


_config("deep-json", "c.json", DEEP_JSON, "nested too deeply")
_config("deep-yaml", "c.yaml", DEEP_YAML, "nested too deeply")
for _name, _map, _needle in [("dev-zero", "/dev/zero", "plant_map: /dev/zero: not a regular"),
                             ("deep", "deep.geojson", "nested too deeply"),
                             ("swapped", "swapped.geojson", "lies outside the field")]:
    _config(f"plant-map-{_name}", "c.yaml", f"plant_map: {_map}\n", _needle, with_mission=True)


@case("out-under-a-file", "is a file, not a folder")
def _(tmp: Path) -> list[str]:
    (tmp / "notes.txt").write_text("mine")
    return ["rehearse", str(write_small_mission(tmp / "m")), "--out", str(tmp / "notes.txt" / "r")]


@case("dataset-generate-out-is-a-file", "not an empty folder")
def _(tmp: Path) -> list[str]:
    (tmp / "notes.txt").write_text("mine")
    return ["dataset", "generate", "--fields", "1", "--out", str(tmp / "notes.txt"), "--quiet"]


@case("dataset-generate-out-under-a-file", "cannot make the dataset folders")
def _(tmp: Path) -> list[str]:
    (tmp / "notes.txt").write_text("mine")
    return ["dataset", "generate", "--fields", "1", "--out", str(tmp / "notes.txt" / "ds"),
            "--quiet"]


# ------------------------------------------------------------------------ the runner
def _snapshot(*roots: Path) -> dict[str, tuple[int, int]]:
    files = {}
    for root in roots:
        for p in [root, *root.rglob("*")]:
            st = p.lstat()
            files[str(p)] = (st.st_size, st.st_mtime_ns)
    return files


def test_the_corpus_is_large_and_its_names_unique():
    names = [name for name, _, _ in CASES]
    assert len(names) >= 150, len(names)
    assert len(set(names)) == len(names)


@pytest.mark.parametrize("name,setup,needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    name, setup, needle, tmp_path, inputs, capsys, monkeypatch
):
    case_dir = tmp_path / "case"
    case_dir.mkdir()
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    argv = [a.replace("{good}", str(inputs)) for a in setup(case_dir)]
    argv = [str(ROOT / a) if a.startswith("missions/") else a for a in argv]
    monkeypatch.chdir(cwd)
    before = _snapshot(tmp_path)  # the case's folder, the cwd, and what lies beside them
    capsys.readouterr()
    tracemalloc.start()
    try:
        rc = main(argv)
    except SystemExit as exit_:  # argparse
        rc = exit_.code
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2, (argv, out, err)
    assert "Traceback" not in err and "Traceback" not in out
    if argv[:2] == ["dataset", "check"] and lines and lines[-1].endswith(str(argv[2])):
        assert lines[-1].split()[0].isdigit() and "problem(s) in" in lines[-1], lines
        assert len(lines) <= 12, lines  # the problems found and a count, not a flood
        lines = lines[:-1]
        assert all(line.startswith(f"{argv[2]}: ") for line in lines), lines
    else:
        assert len(lines) == 1 and lines[0].startswith("error: "), (argv, err)
    assert needle in err, (needle, err)
    assert _snapshot(tmp_path) == before, "a refused input wrote or changed files"
    assert peak < MAX_TRACED_BYTES, f"{peak / 2**20:.0f} MB traced"


def test_a_journal_line_nested_too_deeply_ends_the_journal_there(tmp_path):
    path = tmp_path / "journal.jsonl"
    path.write_text(json.dumps(START) + "\n" + DEEP_JSON + "\n" + json.dumps(START) + "\n")
    assert read_journal(path) == [START]  # as a torn line: what follows it is not trusted


# a few through the installed command in their own process: exit status, stderr, memory
PROCESS_CASES = ["mission-dev-zero", "mission-fifo", "flag-mistyped-check",
                 "dataset-huge-label-check", "flag-sim-serve-param-inf", "pkg-truncated",
                 "import-voc-entity-bomb"]


def _limit_memory() -> None:
    cap = 3 << 30  # address space: a reader that grows without bound dies, not the machine
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


@pytest.mark.parametrize("name", PROCESS_CASES)
def test_bad_input_in_a_real_process(name, tmp_path):
    _, setup, needle = next(c for c in CASES if c[0] == name)
    (tmp_path / "case").mkdir()
    argv = [str(ROOT / a) if a.startswith("missions/") else a for a in setup(tmp_path / "case")]
    aqr_fly = shutil.which("aqr-fly") or str(Path(sys.executable).with_name("aqr-fly"))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run([aqr_fly, *argv], capture_output=True, text=True, timeout=120,
                          preexec_fn=_limit_memory, env=env, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and needle in proc.stderr
