"""Building, loading and signing policy packages; `aqr-fly package` and `aqr-fly keygen`."""

from __future__ import annotations

import json
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

from aqr_field.cli import main
from aqr_field.errors import PackageError
from aqr_field.policy import signing
from aqr_field.policy.capture_net import CaptureNet
from aqr_field.policy.package import FORMAT_NAME, build_package, load_package
from aqr_field.policy.qtable import ScoutQTable

MISSION = Path(__file__).resolve().parents[1] / "missions" / "demo.yaml"
TRAIN_COMMAND = "aqr-fly train --episodes 40 --seed 3 --out runs/t"


def make_run_folder(root: Path, seed: int = 0, cols: int = 10, rows: int = 10) -> Path:
    """An `aqr-fly train` run folder with random (but valid) policies, as train writes it."""
    rng = np.random.default_rng(seed)
    run = root / f"run{seed}"
    run.mkdir(parents=True)
    values = rng.normal(2.0, 2.0, size=(cols * rows, 5))
    ScoutQTable(values, cols=cols, rows=rows, metadata={"episodes": 40}).save(run / "qtable.json")
    shapes = {"fc1": (64, 10), "fc2": (32, 64), "fc3": (5, 32)}
    arrays = {}
    for name, shape in shapes.items():
        arrays[f"{name}.weight"] = rng.normal(0, 1 / np.sqrt(shape[1]), shape).astype(np.float32)
        arrays[f"{name}.bias"] = rng.normal(0, 0.1, shape[0]).astype(np.float32)
    np.savez(run / "capture.npz", **arrays)
    config = {"episodes": 40, "seed": 3, "capture_eps_end": 0.1}
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.json").write_text(
        json.dumps({"final": {"detection_rate": 0.91, "mean_aqr": 2.4, "nan_metric": None}})
    )
    (run / "command.txt").write_text(TRAIN_COMMAND + "\n")
    return run


def tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.fixture
def run_dir(tmp_path):
    return make_run_folder(tmp_path / "runs")


def test_round_trip_keeps_q_values_and_network_outputs(tmp_path, run_dir):
    out = tmp_path / "policies" / "t.aqrpkg"
    built = build_package(
        run_dir / "qtable.json", run_dir / "capture.npz", out,
        field_mission=MISSION, run_dir=run_dir,
    )
    pkg = load_package(out)
    original_q = ScoutQTable.load(run_dir / "qtable.json")
    original_net = CaptureNet.from_npz(run_dir / "capture.npz")
    np.testing.assert_array_equal(pkg.qtable.values, original_q.values)
    states = np.random.default_rng(1).random((2000, 10))
    np.testing.assert_array_equal(pkg.capture.q_values(states), original_net.q_values(states))
    assert pkg.qtable.top_k_region(5) == original_q.top_k_region(5)
    assert built.manifest == pkg.manifest and pkg.signature == "unsigned"

    m = pkg.manifest
    assert m["format"] == FORMAT_NAME and m["format_version"] == 1
    assert m["created_utc"].endswith("Z")
    assert m["training"]["command"] == TRAIN_COMMAND
    assert m["training"]["config"]["episodes"] == 40
    assert m["training"]["final_metrics"]["detection_rate"] == 0.91
    assert m["field"]["mission"] == "demo"
    assert m["field"]["grid"] == {"cols": 10, "rows": 10}
    assert m["field"]["field"]["bounds"]["lat_min"] == -20.54
    assert m["capture"]["architecture"]["layers"] == [10, 64, 32, 5]
    assert m["capture"]["architecture"]["parameters"] == 2949
    assert m["capture"]["deployment_epsilon"] == 0.1 == pkg.capture.epsilon  # capture_eps_end
    features = m["capture"]["input"]["features"]
    assert [f["name"] for f in features][:4] == ["x_n", "z_n", "col_n", "row_n"]
    assert len(features) == 10 and all(f["range"] == [0.0, 1.0] for f in features)
    with zipfile.ZipFile(out) as zf:
        names = zf.namelist()
        qtable_bytes = zf.read("qtable.json")
    assert names == ["manifest.json", "qtable.json", "capture.npz"]
    assert qtable_bytes == (run_dir / "qtable.json").read_bytes()
    assert len(qtable_bytes) <= 4096  # SPEC: the 10x10x5 Q-table JSON stays within 4 KB
    for name in ("qtable.json", "capture.npz"):
        assert m["members"][name]["size"] > 0 and len(m["members"][name]["sha256"]) == 64


def test_deployment_epsilon_override_and_default(tmp_path, run_dir):
    pkg = build_package(
        run_dir / "qtable.json", run_dir / "capture.npz", tmp_path / "a.aqrpkg",
        deployment_epsilon=0.0,
    )
    assert pkg.capture.epsilon == 0.0 and pkg.manifest["training"]["command"] is None
    # no run folder: the documented default
    pkg = build_package(run_dir / "qtable.json", run_dir / "capture.npz", tmp_path / "b.aqrpkg")
    assert pkg.capture.epsilon == 0.05


def test_signed_package_verifies_only_with_its_key(tmp_path, run_dir):
    key, pub = signing.generate_keypair(tmp_path / "signer")
    other_key, other_pub = signing.generate_keypair(tmp_path / "other")
    out = tmp_path / "signed.aqrpkg"
    build_package(
        run_dir / "qtable.json", run_dir / "capture.npz", out, sign_key=key, run_dir=run_dir
    )
    pkg = load_package(out, public_key=pub)
    assert pkg.signature == "verified"
    assert pkg.signer == signing.fingerprint(signing.load_public_key(pub))
    assert load_package(out).signature == "unverified"
    with pytest.raises(PackageError, match="not by the given key"):
        load_package(out, public_key=other_pub)
    unsigned = tmp_path / "unsigned.aqrpkg"
    build_package(run_dir / "qtable.json", run_dir / "capture.npz", unsigned)
    with pytest.raises(PackageError, match="unsigned but a signature is required"):
        load_package(unsigned, public_key=pub)
    with pytest.raises(PackageError, match="no public key was given"):
        load_package(unsigned, require_signature=True)
    with pytest.raises(PackageError, match="private key; pass the .pub"):
        load_package(out, public_key=key)


def test_openssh_ed25519_keys_are_accepted(tmp_path, run_dir):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    raw = Ed25519PrivateKey.generate()
    (tmp_path / "id_ed25519").write_bytes(
        raw.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.OpenSSH,
            serialization.NoEncryption(),
        )
    )
    (tmp_path / "id_ed25519.pub").write_bytes(
        raw.public_key().public_bytes(
            serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH
        )
    )
    out = tmp_path / "ssh.aqrpkg"
    build_package(
        run_dir / "qtable.json", run_dir / "capture.npz", out, sign_key=tmp_path / "id_ed25519"
    )
    assert load_package(out, public_key=tmp_path / "id_ed25519.pub").signature == "verified"


def test_keygen_cli_writes_0600_key_and_refuses_to_overwrite(tmp_path, capsys):
    key = tmp_path / "fleet"
    assert main(["keygen", "--out", str(key)]) == 0
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    pub = key.with_name("fleet.pub")
    assert b"BEGIN PUBLIC KEY" in pub.read_bytes()
    before = tree(tmp_path)
    capsys.readouterr()
    assert main(["keygen", "--out", str(key)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "refusing to overwrite" in err and err.count("\n") == 1
    assert tree(tmp_path) == before


def test_package_cli_from_run_then_inspect(tmp_path, run_dir, capsys):
    out = tmp_path / "policies" / "cli.aqrpkg"
    key = tmp_path / "k"
    assert main(["keygen", "--out", str(key)]) == 0
    rc = main(
        ["package", "--from-run", str(run_dir), "--out", str(out), "--sign", str(key),
         "--field", str(MISSION)]
    )
    assert rc == 0, capsys.readouterr().err
    pkg = load_package(out, public_key=f"{key}.pub")
    assert pkg.manifest["packaging_command"].startswith(f"aqr-fly package --from-run {run_dir}")
    assert pkg.manifest["training"]["command"] == TRAIN_COMMAND
    # --qtable/--capture from the same run folder picks up the run's metadata as well
    out2 = tmp_path / "policies" / "cli2.aqrpkg"
    rc = main(
        ["package", "--qtable", str(run_dir / "qtable.json"), "--capture",
         str(run_dir / "capture.npz"), "--out", str(out2)]
    )
    assert rc == 0
    assert load_package(out2).manifest["training"]["config"]["seed"] == 3


def test_package_cli_refuses_existing_out_unless_force(tmp_path, run_dir, capsys):
    out = tmp_path / "p.aqrpkg"
    args = ["package", "--from-run", str(run_dir), "--out", str(out)]
    assert main(args) == 0
    first = out.read_bytes()
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "already exists (pass --force to overwrite)" in err and err.count("\n") == 1
    assert out.read_bytes() == first
    assert main([*args, "--epsilon", "0.2", "--force"]) == 0
    assert load_package(out).capture.epsilon == 0.2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.aqrpkg", "runs"]  # no temp files


def _bad_inputs(tmp_path: Path, run_dir: Path) -> list[tuple[list[str], str]]:
    bad = tmp_path / "bad"
    bad.mkdir()
    doc = json.loads((run_dir / "qtable.json").read_text())
    doc["values"][3][2] = float("nan")
    (bad / "nan.json").write_text(json.dumps(doc))
    (bad / "short.json").write_text(json.dumps({"format": "aqr-field/scout-qtable"}))
    arrays = dict(np.load(run_dir / "capture.npz"))
    arrays["fc2.weight"] = arrays["fc2.weight"][:, :60]
    np.savez(bad / "shape.npz", **arrays)
    (bad / "weights.pt").write_bytes(b"\x80\x04\x95fake torch pickle")
    mission = bad / "grid12.yaml"
    mission.write_text(MISSION.read_text().replace("grid: {cols: 10, rows: 10}",
                                                   "grid: {cols: 12, rows: 10}"))
    q, c = str(run_dir / "qtable.json"), str(run_dir / "capture.npz")
    out = str(tmp_path / "out" / "x.aqrpkg")
    return [
        (["--qtable", str(bad / "nan.json"), "--capture", c, "--out", out], "not a finite"),
        (["--qtable", str(bad / "short.json"), "--capture", c, "--out", out], "missing"),
        (["--qtable", q, "--capture", str(bad / "shape.npz"), "--out", out], "fc2.weight"),
        (["--qtable", q, "--capture", str(bad / "weights.pt"), "--out", out], "pickle"),
        (["--qtable", q, "--capture", str(bad / "missing.npz"), "--out", out], "cannot read"),
        (["--qtable", q, "--out", out], "both --qtable"),
        (["--from-run", str(bad), "--out", out], "qtable.json is missing"),
        (["--from-run", str(run_dir), "--qtable", q, "--out", out], "do not also give"),
        (["--from-run", str(run_dir), "--out", str(tmp_path / "out" / "x.zip")], ".aqrpkg"),
        (["--from-run", str(run_dir), "--out", out, "--epsilon", "1.5"], "--epsilon"),
        (["--from-run", str(run_dir), "--out", out, "--field", str(mission)], "12x10"),
        (["--from-run", str(run_dir), "--out", out, "--sign", str(bad / "nokey")], "cannot read"),
        (["--from-run", str(run_dir), "--out", out, "--sign", q], "not an unencrypted Ed25519"),
    ]


def test_package_cli_refuses_bad_inputs_and_writes_nothing(tmp_path, run_dir, capsys):
    cases = _bad_inputs(tmp_path, run_dir)
    before = tree(tmp_path)
    for argv, message in cases:
        capsys.readouterr()
        assert main(["package", *argv]) == 2, argv
        captured = capsys.readouterr()
        assert captured.err.startswith("error: ") and captured.err.count("\n") == 1, captured.err
        assert message in captured.err, (argv, captured.err)
        assert "Traceback" not in captured.err
    assert tree(tmp_path) == before
    assert not (tmp_path / "out").exists()


def test_flight_path_imports_no_torch():
    import subprocess
    import sys

    code = (
        "import sys, argparse; import aqr_field.policy.package; "
        "from aqr_field.cli import inspect_cmd, package; "
        "sub = argparse.ArgumentParser().add_subparsers(); "
        "inspect_cmd.register(sub); package.register(sub); "
        "sys.exit(1 if 'torch' in sys.modules else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_real_training_run_packages_and_inspects(tmp_path, capsys):
    """train -> package -> inspect with the real `aqr-fly train` run folder format."""
    run = tmp_path / "runs" / "tiny"
    assert main(["train", "--episodes", "3", "--seed", "1", "--out", str(run), "--quiet"]) == 0
    out = tmp_path / "policies" / "tiny.aqrpkg"
    argv = ["package", "--from-run", str(run), "--out", str(out), "--field", str(MISSION)]
    assert main(argv) == 0
    pkg = load_package(out)
    np.testing.assert_array_equal(pkg.qtable.values, ScoutQTable.load(run / "qtable.json").values)
    states = np.random.default_rng(0).random((500, 10))
    np.testing.assert_array_equal(
        pkg.capture.q_values(states), CaptureNet.from_npz(run / "capture.npz").q_values(states)
    )
    m = pkg.manifest
    assert m["training"]["command"] == (run / "command.txt").read_text().strip()
    assert m["training"]["config"]["episodes"] == 3
    assert m["training"]["final_metrics"]["episodes"] == 3
    assert m["capture"]["deployment_epsilon"] == m["training"]["config"]["capture_eps_end"]
    assert m["members"]["qtable.json"]["size"] <= 4096
    capsys.readouterr()
    assert main(["inspect", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "trained by" in printed and "2,949 parameters" in printed


def test_shipped_demo_package_verifies_and_says_how_it_was_made():
    demo = Path(__file__).resolve().parents[1] / "policies" / "demo.aqrpkg"
    pkg = load_package(demo)
    training = pkg.manifest["training"]
    assert training["command"].startswith("aqr-fly train ")
    assert pkg.manifest["packaging_command"].startswith("aqr-fly package ")
    assert training["config"]["episodes"] == training["final_metrics"]["episodes"]
    assert pkg.manifest["field"]["mission"] == "demo"
    assert (pkg.qtable.cols, pkg.qtable.rows) == (10, 10)
