"""``aqr-fly sweep --address``: a tiny sweep sent to a real Ray head on loopback by address.

The head is ``ray start --head --block`` in its own process group and temp dir (so it
cannot be mistaken for another session's Ray), killed by that group's id; the sweep is
the real CLI in a subprocess, so its driver connects by address instead of starting Ray.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from aqr_field.cli import main
from aqr_field.sweep.code_version import sources_hash

pytest.importorskip("ray")

RAY = Path(sys.executable).with_name("ray")
SWEEP = {
    "name": "by_address",
    "kind": "train",
    "params": {"episodes": 2, "field_rows": 6, "plants_per_row": 12, "scout_steps": 20,
               "capture_steps": 12, "capture_dqn": False},
    "grid": {"seed": [0]},
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep(*args: str) -> subprocess.CompletedProcess:
    code = "import sys; from aqr_field.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, "sweep", *args], capture_output=True,
                          text=True, timeout=300, check=False)


def _wait_for_head(head: subprocess.Popen, port: int) -> None:
    """Until the head's GCS port accepts connections (or the head exits)."""
    for _ in range(600):
        if head.poll() is not None:
            pytest.fail(f"ray start exited {head.returncode}: {head.stdout.read()[-2000:]}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            try:
                head.wait(timeout=0.2)  # poll interval on a real process
            except subprocess.TimeoutExpired:
                pass
    pytest.fail("the Ray head never opened its port")


@pytest.fixture
def ray_head():
    if not RAY.is_file():
        pytest.skip("no ray command next to this python")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="aqr-ray-", dir="/tmp")  # short: Ray's socket paths
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    head = subprocess.Popen(
        [str(RAY), "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
         "--port", str(port), "--num-cpus", "1", "--include-dashboard", "false",
         "--temp-dir", temp, "--disable-usage-stats"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        start_new_session=True)
    try:
        _wait_for_head(head, port)
        yield head, f"127.0.0.1:{port}"
    finally:
        _stop(head)
        shutil.rmtree(temp, ignore_errors=True)


def _stop(head: subprocess.Popen) -> None:
    """Kill this head's process group (GCS, raylet, its workers) and nothing else; SIGKILL
    because SIGTERM makes ``ray start --block`` wait half a minute for a graceful stop."""
    try:
        os.killpg(head.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    head.wait(timeout=60)


def test_a_sweep_runs_on_a_ray_head_by_address_and_a_dead_address_is_one_line(tmp_path,
                                                                               ray_head):
    head, address = ray_head
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(SWEEP, sort_keys=False))
    out = tmp_path / "out"
    done = _sweep(str(path), "--out", str(out), "--address", address)
    assert done.returncode == 0, done.stderr[-3000:]
    # the driver joined the head instead of starting its own Ray
    assert "Connecting to existing Ray cluster" in done.stderr
    doc = json.loads((out / "seed=0" / "result.json").read_text())
    assert doc["metrics"]["converged_mean_aqr"] >= 0
    assert doc["code"]["sources"] == sources_hash()
    assert "seed=0" in (out / "trials.csv").read_text()

    # the head is gone: the same address is refused in one line, nothing is written
    _stop(head)
    again = _sweep(str(path), "--out", str(tmp_path / "again"), "--address", address)
    assert again.returncode == 2
    assert again.stderr.strip().splitlines() == [
        f"error: --address {address}: no Ray cluster answers there (Connection refused)"]
    assert not (tmp_path / "again").exists()


@pytest.mark.parametrize("address", ["nohost", "127.0.0.1:0", "ray://:10001"])
def test_an_address_that_is_not_host_port_is_one_line(tmp_path, capsys, address):
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(SWEEP, sort_keys=False))
    assert main(["sweep", str(path), "--out", str(tmp_path / "out"), "--address", address]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: --address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto"]
    assert not (tmp_path / "out").exists()
