"""A live run folder is locked: ``--force`` and ``--resume`` refuse it in one line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

from exec_support import AQR_FLY, write_small_mission

from aqr_field.cli import main
from aqr_field.flight.journal import read_journal


def _wait_for(path, what: str, proc) -> None:
    """Poll (a child process, not a simulated clock) until ``what`` is journalled."""
    while proc.poll() is None:
        if path.exists() and any(e["ev"] == what for e in read_journal(path)):
            return
        time.sleep(0.05)
    raise AssertionError(f"the run ended (exit {proc.returncode}) before {what!r}")


def test_force_and_resume_refuse_a_folder_another_aqr_fly_is_writing(tmp_path, capsys):
    mission = write_small_mission(tmp_path / "m", scout_steps=60, capture_steps=2)
    out = tmp_path / "run"
    live = subprocess.Popen(
        [*AQR_FLY, "rehearse", str(mission), "--out", str(out), "--no-report", "--plain"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        _wait_for(out / "journal.jsonl", "preflight_ok", live)
        live.send_signal(signal.SIGSTOP)  # still alive, still holding the folder
        before = (out / "journal.jsonl").read_bytes()
        for flags in (["--out", str(out), "--force"], ["--resume", str(out)]):
            assert main(["rehearse", str(mission), *flags, "--no-report"]) == 2, flags
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and "a live run is writing there" in err[0], err
            assert f"pid {live.pid}" in err[0]
        assert (out / "journal.jsonl").read_bytes() == before
        live.send_signal(signal.SIGCONT)
        assert live.wait(timeout=600) == 0, live.stderr.read()
    finally:
        if live.poll() is None:
            os.kill(live.pid, signal.SIGCONT)
            live.kill()
            live.wait()
    events = read_journal(out / "journal.jsonl")
    assert [e["ev"] for e in events].count("run_start") == 1 and events[-1]["ev"] == "run_end"
    assert json.loads((out / "summary.json").read_text())["frames"] > 0
    # the run over, its lock is free: --force replaces the folder
    assert main(["rehearse", str(mission), "--out", str(out), "--force", "--no-report",
                 "--no-images"]) == 0
    assert [e["ev"] for e in read_journal(out / "journal.jsonl")].count("run_start") == 1
    assert (out / "journal.jsonl").read_bytes()[: len(before)] != before
