"""A run whose disk fills up: frames dropped, and still a summary, the landings and
``run_end`` on record, exit status 5 (``ExitStatus.DISK_FULL``) and one line saying so.

The full disk is real: a 600 KiB tmpfs as ``--out``, mounted in a user and mount
namespace (``unshare -rm``: no root needed), the run folder copied out before the
namespace goes. Skipped where the kernel allows no user namespaces.
"""

from __future__ import annotations

import json
import shlex
import subprocess

import pytest
from exec_support import AQR_FLY, write_small_mission

from aqr_field.exit_status import ExitStatus
from aqr_field.flight.journal import read_journal


def _namespaces() -> bool:
    try:
        return subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode == 0
    except OSError:
        return False


@pytest.mark.skipif(not _namespaces(), reason="no user namespaces (unshare -rm) here")
def test_a_full_disk_ends_with_a_summary_the_landings_and_exit_5(tmp_path):
    mission = write_small_mission(tmp_path / "m", scout_steps=20, capture_steps=4)
    disk, copy = tmp_path / "disk", tmp_path / "copy"
    disk.mkdir()
    fly = shlex.join([*AQR_FLY, "rehearse", str(mission), "--out", str(disk / "run"),
                      "--plain", "--image-size", "320x180"])
    script = (f"mount -t tmpfs -o size=600k tmpfs {disk} && {{ {fly}; code=$?; "
              f"cp -r {disk / 'run'} {copy}; exit $code; }}")
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == ExitStatus.DISK_FULL, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    err = done.stderr.strip().splitlines()
    assert err[-1].startswith("disk full: ") and "frames dropped" in err[-1], err[-3:]
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["disk_full"] and summary["frames_dropped"] > 0
    assert summary["journal_write_failures"] == 0  # the reserve held what the end needed
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    events = read_journal(copy / "journal.jsonl")
    landed = {e["vehicle"] for e in events if e["ev"] == "landed"}
    assert landed == {"scout", "capture"}
    assert events[-1]["ev"] == "run_end" and events[-1]["summary"]["disk_full"]
    assert not (copy / "journal.jsonl.reserve").exists()  # given back at the end
