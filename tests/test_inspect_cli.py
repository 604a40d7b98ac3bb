"""`aqr-fly inspect` on good packages, and a corpus of tampered ones it must refuse.

The corpus is generated here from one good package: every case is a real archive a
user could be handed, refused through the real CLI with exit 2 and one line, and
nothing is written anywhere (no extraction, no --png, no stray files).
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from test_package import MISSION, make_run_folder, tree

from aqr_field.cli import main
from aqr_field.policy import signing
from aqr_field.policy.package import build_package, load_package

ARROWS = "↑↓→←●"


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A signed good package, its members, and its key pair."""
    root = tmp_path_factory.mktemp("good")
    run = make_run_folder(root / "runs", seed=5)
    key, pub = signing.generate_keypair(root / "key")
    out = root / "good.aqrpkg"
    build_package(
        run / "qtable.json", run / "capture.npz", out,
        field_mission=MISSION, sign_key=key, run_dir=run,
    )
    with zipfile.ZipFile(out) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    return {"path": out, "members": members, "key": key, "pub": pub}


def _zip(entries: list[tuple[str, bytes]] | dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    items = entries.items() if isinstance(entries, dict) else entries
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the duplicate-name case is deliberate
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for name, raw in items:
                zf.writestr(name, raw)
    return buf.getvalue()


def _resealed(members: dict[str, bytes], key: Path | None = None, **changes) -> bytes:
    """Members with some replaced and the manifest's checksums updated to match
    (so verification gets past the hashes to the deeper check), re-signed if ``key``."""
    members = {**members, **changes}
    manifest = json.loads(members["manifest.json"])
    for name in ("qtable.json", "capture.npz"):
        raw = members[name]
        manifest["members"][name] = {"sha256": hashlib.sha256(raw).hexdigest(), "size": len(raw)}
    members["manifest.json"] = json.dumps(manifest, indent=2, sort_keys=True).encode()
    if key is not None:
        members["manifest.sig"] = signing.sign(
            members["manifest.json"], signing.load_private_key(key)
        )
    return _zip(members)


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _capture_arrays(good) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(good["members"]["capture.npz"]), allow_pickle=False) as npz:
        return {k: npz[k].copy() for k in npz.files}


def _manifest(good, **updates) -> bytes:
    manifest = json.loads(good["members"]["manifest.json"])
    for dotted, value in updates.items():
        node = manifest
        *path, last = dotted.split("__")
        for part in path:
            node = node[part]
        node[last] = value
    return json.dumps(manifest, indent=2, sort_keys=True).encode()


def corpus(good) -> dict[str, tuple[bytes, str, bool]]:
    """name -> (archive bytes, expected error fragment, needs the public key)."""
    m = good["members"]
    key = good["key"]
    q_doc = json.loads(m["qtable.json"])
    q_doc["values"][17][1] = float("nan")
    nan_qtable = json.dumps(q_doc).encode()
    q_doc = json.loads(m["qtable.json"])
    q_doc["values"] = q_doc["values"][:99]
    short_qtable = json.dumps(q_doc).encode()

    arrays = _capture_arrays(good)
    wrong_shape = {**arrays, "fc2.weight": arrays["fc2.weight"][:, :63]}
    nan_weight = {**arrays, "fc3.bias": arrays["fc3.bias"].copy()}
    nan_weight["fc3.bias"][4] = np.nan
    object_npz = {**arrays, "fc1.bias": np.array([{"x": 1}] * 64, dtype=object)}
    buf = io.BytesIO()
    np.savez(buf, **object_npz)  # np.savez pickles object arrays; loading must refuse
    object_npz_bytes = buf.getvalue()

    flipped = bytearray(m["qtable.json"])
    flipped[200] ^= 0x01
    raw = bytearray(good["path"].read_bytes())
    start = raw.index(b"capture.npz") + 40  # inside capture.npz's deflated data
    raw[start] ^= 0xFF
    archive = good["path"].read_bytes()
    pickled = pickle.dumps({"fc1.weight": [0.0]})
    symlink = io.BytesIO()
    with zipfile.ZipFile(symlink, "w") as zf:
        for name, data in m.items():
            zf.writestr(name, data)
        info = zipfile.ZipInfo("link")
        info.external_attr = (0o120777 << 16)
        zf.writestr(info, "/etc/passwd")

    signed_tampered = dict(m)
    signed_tampered["manifest.json"] = _manifest(good, capture__deployment_epsilon=0.9)
    return {
        "flipped byte in qtable.json": (
            _zip({**m, "qtable.json": bytes(flipped)}), "checksum mismatch in qtable.json", False
        ),
        "flipped byte in the archive": (bytes(raw), "capture.npz", False),
        "renamed member": (
            _zip({("qtable2.json" if k == "qtable.json" else k): v for k, v in m.items()}),
            "unexpected member 'qtable2.json'", False,
        ),
        "extra member": (_zip({**m, "notes.txt": b"hi"}), "unexpected member 'notes.txt'", False),
        "missing member": (
            _zip({k: v for k, v in m.items() if k != "capture.npz"}),
            "missing member 'capture.npz'", False,
        ),
        "duplicate member": (
            _zip([*m.items(), ("qtable.json", m["qtable.json"])]), "appears twice", False
        ),
        "zip-slip ..": (_zip({**m, "../evil.json": b"{}"}), "climbs out of the archive", False),
        "zip-slip absolute": (_zip({**m, "/tmp/evil.json": b"{}"}), "absolute path", False),
        "zip-slip backslash": (_zip({**m, "..\\evil.json": b"{}"}), "backslash", False),
        "symlink member": (symlink.getvalue(), "symlink", False),
        "wrong shape": (
            _resealed(m, key, **{"capture.npz": _npz(wrong_shape)}),
            "fc2.weight has shape (32, 63)", False,
        ),
        "NaN weight": (
            _resealed(m, key, **{"capture.npz": _npz(nan_weight)}), "fc3.bias holds non-finite",
            False,
        ),
        "NaN in Q-table": (
            _resealed(m, key, **{"qtable.json": nan_qtable}), "values[17][1]", False
        ),
        "short Q-table": (_resealed(m, key, **{"qtable.json": short_qtable}), "99 rows", False),
        "object-dtype npz": (
            _resealed(m, key, **{"capture.npz": object_npz_bytes}), "pickled (object)", False
        ),
        "pickle as capture.npz": (
            _resealed(m, key, **{"capture.npz": pickled}), "holds pickled data", False
        ),
        "pickle member": (_zip({**m, "capture.pt": pickled}), "pickle/torch file", False),
        "oversized member": (
            _zip({**m, "qtable.json": b" " * (5 * 1024 * 1024)}), "byte limit", False
        ),
        "bad signature": (_zip(signed_tampered), "bad signature", True),
        "signature stripped": (
            _zip({k: v for k, v in m.items() if k != "manifest.sig"}), "manifest.sig is missing",
            False,
        ),
        "unsigned, key required": (
            _resealed({k: v for k, v in m.items() if k != "manifest.sig"}, None,
                      **{"manifest.json": _manifest(good, signature=None)}),
            "unsigned but a signature is required", True,
        ),
        "unknown version": (
            _zip({**m, "manifest.json": _manifest(good, format_version=2)}),
            "unknown format version 2", False,
        ),
        "wrong format name": (
            _zip({**m, "manifest.json": _manifest(good, format="something/else")}),
            "not 'aqr-field/policy-package'", False,
        ),
        "manifest pins another member": (
            _zip({**m, "manifest.json": _manifest(
                good, members__extra={"sha256": "0" * 64, "size": 1})}),
            "a package pins exactly", False,
        ),
        "manifest not JSON": (_zip({**m, "manifest.json": b"{nope"}), "not valid JSON", False),
        "epsilon out of range": (
            _resealed(m, key, **{"manifest.json": _manifest(good, capture__deployment_epsilon=3)}),
            "deployment_epsilon", False,
        ),
        "truncated zip": (archive[: len(archive) // 2], "truncated or damaged zip archive", False),
        "not a zip": (b"definitely not a policy package\n", "not a zip archive", False),
        "empty file": (b"", "not a zip archive", False),
    }


def test_corpus_is_large_enough(good):
    assert len(corpus(good)) >= 12


def test_every_tampered_package_is_refused_with_one_line(good, tmp_path, capsys, monkeypatch):
    cases = corpus(good)
    work = tmp_path / "work"
    work.mkdir()
    for i, (data, _, _) in enumerate(cases.values()):
        (work / f"case{i:02d}.aqrpkg").write_bytes(data)
    outputs = tmp_path / "outputs"
    outputs.mkdir()
    monkeypatch.chdir(outputs)
    before = tree(tmp_path)
    parent_before = sorted(p.name for p in tmp_path.parent.iterdir())
    for i, (name, (_, message, needs_key)) in enumerate(cases.items()):
        argv = ["inspect", str(work / f"case{i:02d}.aqrpkg"), "--png", str(outputs / "q.png")]
        if needs_key:
            argv += ["--public-key", str(good["pub"])]
        capsys.readouterr()
        rc = main(argv)
        captured = capsys.readouterr()
        assert rc == 2, f"{name}: exit {rc}"
        assert captured.out == "", name
        assert captured.err.startswith("error: ") and captured.err.count("\n") == 1, (
            f"{name}: {captured.err!r}"
        )
        assert message in captured.err, f"{name}: {captured.err!r}"
    assert tree(tmp_path) == before  # nothing extracted, no figure, no stray files
    assert sorted(p.name for p in tmp_path.parent.iterdir()) == parent_before
    assert not Path("/tmp/evil.json").exists()


def test_good_package_passes_the_same_checks(good):
    pkg = load_package(good["path"], public_key=good["pub"])
    assert pkg.signature == "verified"


def test_inspect_prints_manifest_heatmap_arrows_region_and_size(good, capsys):
    assert main(["inspect", str(good["path"]), "--public-key", str(good["pub"])]) == 0
    out = capsys.readouterr().out
    pkg = load_package(good["path"])
    q = pkg.qtable
    assert "aqr-field/policy-package v1" in out
    assert "verified" in out
    assert "aqr-fly train --episodes 40" in out
    assert "mission demo" in out
    assert "2,949 parameters" in out
    region = q.top_k_region(5)
    assert f"cols {region.col_min}..{region.col_max}" in out
    assert f"rows {region.row_min}..{region.row_max}" in out
    # the grid: north (row 9) printed first, row 0 last; each row's arrows are the
    # greedy actions of that row, west to east
    lines = [ln for ln in out.splitlines() if ln.strip()[:1].isdigit() and any(
        a in ln for a in ARROWS)]
    assert [int(ln.split()[0].rstrip("→↑↓←●")) for ln in lines] == list(range(9, -1, -1))
    for line, row in zip(lines, range(9, -1, -1), strict=True):
        arrows = [ch for ch in line if ch in ARROWS]
        expected = [ARROWS[q.greedy_action(row * q.cols + c)] for c in range(q.cols)]
        assert arrows == expected, row
    assert out.count("*") >= 5  # top-5 cells marked


def test_inspect_json_is_machine_readable(good, capsys):
    assert main(["inspect", str(good["path"]), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    pkg = load_package(good["path"])
    q = pkg.qtable
    assert doc["signature"] == "unverified"
    assert doc["capture"]["parameters"] == 2949
    assert doc["scout"]["grid"] == {"cols": 10, "rows": 10}
    assert doc["scout"]["greedy_action"][3][7] == q.greedy_action(3 * 10 + 7)
    np.testing.assert_allclose(doc["scout"]["max_q"], q.value_grid, atol=1e-6)
    cells = doc["scout"]["top_k_region"]["cells"]
    assert [tuple(c) for c in cells] == list(q.top_k_region(5).cells)
    assert doc["members"]["qtable.json"]["size"] <= 4096


def test_inspect_png(good, tmp_path, capsys):
    png = tmp_path / "policy.png"
    assert main(["inspect", str(good["path"]), "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[0] > 300 and img.shape[1] > 300
    assert main(["inspect", str(good["path"]), "--png", str(tmp_path / "x.jpg")]) == 2
    assert main(["inspect", str(good["path"]), "--top-k", "0"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.png"]


def test_inspect_missing_file(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "nope.aqrpkg")]) == 2
    err = capsys.readouterr().err
    assert "cannot read policy package" in err and err.count("\n") == 1


def test_random_byte_damage_is_refused_as_package_errors_only(good):
    """Random 1-3 byte corruptions anywhere in the file: a PackageError or, where the
    bytes hit nothing that matters (a timestamp), the very same verified content."""
    from aqr_field.errors import PackageError
    from aqr_field.policy.package import load_package_bytes

    data = good["path"].read_bytes()
    reference = load_package(good["path"])
    rng = np.random.default_rng(0)
    refused = 0
    for _ in range(500):
        damaged = bytearray(data)
        for _ in range(rng.integers(1, 4)):
            damaged[rng.integers(len(damaged))] = rng.integers(256)
        try:
            pkg = load_package_bytes(bytes(damaged), "damaged.aqrpkg")
        except PackageError as err:
            assert "\n" not in str(err)
            refused += 1
            continue
        np.testing.assert_array_equal(pkg.qtable.values, reference.qtable.values)
        assert pkg.manifest == reference.manifest
    assert refused > 450


def test_fly_refuses_a_tampered_package_and_writes_nothing(good, tmp_path, capsys):
    """Flying goes through the same verification: a changed Q-table never gets airborne."""
    (tmp_path / "missions").mkdir()
    (tmp_path / "policies").mkdir()
    (tmp_path / "missions" / "demo.yaml").write_text(MISSION.read_text())
    m = good["members"]
    flipped = bytearray(m["qtable.json"])
    flipped[300] ^= 0x01
    (tmp_path / "policies" / "demo.aqrpkg").write_bytes(_zip({**m, "qtable.json": bytes(flipped)}))
    before = tree(tmp_path)
    assert main([str(tmp_path / "missions" / "demo.yaml")]) == 2
    err = capsys.readouterr().err
    assert "checksum mismatch in qtable.json" in err and err.count("\n") == 1
    assert tree(tmp_path) == before and not (tmp_path / "runs").exists()
