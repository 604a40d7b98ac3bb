"""MAVSDK's log: counted by kind into the journal, one console line per warning kind."""

from __future__ import annotations

from test_link_loss import events_of
from test_mavsdk_mission import fly_mavlink

from aqr_field.vehicles.mavsdk_log import LogTally, log_kind


def test_a_flood_of_one_message_is_one_kind_with_its_count():
    tally = LogTally()
    firsts = [tally.record("warning", "Sending message failed") for _ in range(48)]
    firsts.append(tally.record("info", "New system on: 127.0.0.1:14587 (system ID: 8)"))
    firsts.append(tally.record("info", "New system on: 127.0.0.1:14588 (system ID: 9)"))
    assert firsts.count(True) == 2  # the console hears each kind once
    entries = tally.snapshot()
    assert entries[0] == {"level": "warning", "kind": "Sending message failed",
                          "first": "Sending message failed", "count": 48}
    assert entries[1]["kind"] == "New system on: #:# (system ID: #)"
    assert entries[1]["count"] == 2
    assert log_kind("took 0.52 s") == log_kind("took 12 s")


def test_a_run_through_mavsdk_journals_the_library_s_log_counts(tmp_path):
    summary, _, _, run_dir = fly_mavlink(tmp_path, lambda f, m: None, scout_steps=2,
                                         capture_steps=1)
    assert isinstance(summary, dict), summary
    (record,) = events_of(run_dir, "library_log")
    kinds = {e["kind"]: e for e in record["kinds"]}
    new_system = [e for k, e in kinds.items() if k.startswith("New system on")]
    assert new_system and all(e["count"] >= 1 for e in new_system)
