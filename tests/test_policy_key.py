"""A mission's ``policy_public_key``: flight refuses a package that key did not sign."""

from __future__ import annotations

import pytest
from exec_support import write_small_mission

from aqr_field.cli import main
from aqr_field.policy import signing
from aqr_field.policy.package import build_package


@pytest.fixture
def mission(tmp_path):
    path = write_small_mission(tmp_path / "m")  # its policy.aqrpkg is unsigned
    signing.generate_keypair(tmp_path / "m" / "signer")
    signing.generate_keypair(tmp_path / "m" / "other")
    text = path.read_text().replace("policy: policy.aqrpkg",
                                    "policy: policy.aqrpkg\npolicy_public_key: signer.pub")
    path.write_text(text)
    return path


def _sign(mission, key_name: str) -> None:
    folder = mission.parent
    build_package(folder / "q.json", folder / "c.npz", folder / "policy.aqrpkg",
                  sign_key=folder / key_name, deployment_epsilon=0.0, overwrite=True)


def _refused(argv, needle, capsys, out=None):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert "Traceback" not in err
    if out is not None:
        assert not out.exists()


def test_an_unsigned_package_is_refused_by_check_and_by_flight(mission, capsys, tmp_path):
    _refused(["check", str(mission)], "unsigned but a signature is required", capsys)
    out = tmp_path / "run"
    _refused(["rehearse", str(mission), "--out", str(out), "--plain", "--no-images"],
             "unsigned but a signature is required", capsys, out)


def test_a_package_signed_by_another_key_is_refused(mission, capsys, tmp_path):
    _sign(mission, "other")
    out = tmp_path / "run"
    _refused(["rehearse", str(mission), "--out", str(out), "--plain", "--no-images"],
             "not by the given key", capsys, out)


def test_a_package_signed_by_the_key_passes(mission, capsys):
    _sign(mission, "signer")
    assert main(["check", str(mission)]) == 0


def test_a_missing_key_file_is_named(mission, capsys):
    mission.write_text(mission.read_text().replace("signer.pub", "nope.pub"))
    _refused(["check", str(mission)], "policy_public_key", capsys)


def test_without_the_key_an_unsigned_package_still_flies_checks(mission, capsys):
    mission.write_text(mission.read_text().replace("policy_public_key: signer.pub\n", ""))
    assert main(["check", str(mission)]) == 0
