"""The DQN's handover wait: journalled as it goes, so a resumed run waits only the rest."""

from __future__ import annotations

import asyncio

import numpy as np

from aqr_field.flight.coordinator import Coordinator
from aqr_field.flight.journal import Journal, ResumeState, read_journal
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.vehicles.base import Clock


class StepClock(Clock):
    """A simulated clock: sleeping advances it at once (nothing else runs in these tests)."""

    def __init__(self):
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.t += seconds
        await asyncio.sleep(0)


def _coordinator(journal, clock, wait_s):
    table = ScoutQTable(np.arange(20, dtype=float).reshape(4, 5), cols=2, rows=2)
    return Coordinator(table, 1, journal, clock, wait_s=wait_s)


def test_a_resumed_wait_waits_only_what_was_left(tmp_path):
    path = tmp_path / "journal.jsonl"
    clock = StepClock()
    journal = Journal(path)
    source, _ = asyncio.run(_coordinator(journal, clock, 10.0).region_for_capture())
    assert source.startswith("prior (scout late") and clock.t == 10.0
    events = read_journal(path)
    waits = [e["elapsed_s"] for e in events if e["ev"] == "handover_wait"]
    assert waits == [float(k) for k in range(1, 11)]
    # killed after 7 s of it: the journal says so, and the resumed wait is the other 3 s
    journal.close()
    kept = [e for e in events if e["ev"] != "handover_wait" or e["elapsed_s"] <= 7.0]
    state = ResumeState.from_events([e for e in kept if e["ev"] != "region"])
    assert state.handover_waited_s == 7.0 and state.region is None
    clock2 = StepClock()
    resumed = _coordinator(Journal(tmp_path / "again.jsonl"), clock2, 10.0)
    source, _ = asyncio.run(resumed.region_for_capture(waited_s=state.handover_waited_s))
    assert source.startswith("prior (scout late") and clock2.t == 3.0


def test_a_region_produced_during_the_wait_ends_it(tmp_path):
    clock = StepClock()
    coord = _coordinator(Journal(tmp_path / "journal.jsonl"), clock, 10.0)

    async def scout_then_capture():
        async def scout():
            await clock.sleep(0.5)  # let the capture side start waiting
            coord.add_positions([(1.0, 1.0)], _Grid())
            coord.scout_done()

        task = asyncio.ensure_future(scout())
        got = await coord.region_for_capture()
        await task
        return got

    source, _ = asyncio.run(scout_then_capture())
    assert source == "observed" and clock.t < 10.0


class _Grid:
    """The one method ``add_positions`` reads: every point is in cell (0, 0)."""

    def field_cell_of_enu(self, e, n):
        return np.zeros(len(e), dtype=int), np.zeros(len(n), dtype=int)
