"""Preflight's PX4 parameter reads and sets: an unanswered one is tried again, and after
the last try preflight fails with one line naming the parameter."""

from __future__ import annotations

import asyncio

import pytest

from aqr_field.errors import CommandRejected, CommandTimeout, VehicleError
from aqr_field.flight import autopilot_params
from aqr_field.flight.autopilot_params import AutopilotParam, apply_params, describe_params


class FlakyParams:
    """PX4 parameters over a link that drops the first ``silent`` requests (a loaded
    MAVLink link: MAVSDK's param plugin times out), or refuses ``refused``."""

    name = "px4"

    def __init__(self, values: dict[str, float], silent: int = 0, refused: str | None = None):
        self.values, self.silent, self.refused = dict(values), silent, refused
        self.requests = 0

    def _answer(self, name: str) -> None:
        self.requests += 1
        if self.silent > 0:
            self.silent -= 1
            raise CommandTimeout(f"px4: read {name}: no answer (TIMEOUT)")
        if name == self.refused:
            raise CommandRejected(f"px4: set {name} refused by the autopilot (WRONG_TYPE)")

    async def get_param(self, name: str, integer: bool) -> float:
        self._answer(name)
        return self.values[name]

    async def set_param(self, name: str, value: float, integer: bool) -> None:
        self._answer(name)
        self.values[name] = value


PARAMS = [AutopilotParam("NAV_DLL_ACT", 2, True, "link loss: return")]


@pytest.fixture(autouse=True)
def no_wait(monkeypatch):
    monkeypatch.setattr(autopilot_params, "PARAM_RETRY_S", 0.0)


def test_timeouts_short_of_the_limit_are_retried_and_the_value_set():
    px4 = FlakyParams({"NAV_DLL_ACT": 0}, silent=autopilot_params.PARAM_TRIES - 1)
    records = asyncio.run(apply_params(px4, PARAMS, set_them=True))
    assert px4.values["NAV_DLL_ACT"] == 2
    assert records == [{"name": "NAV_DLL_ACT", "was": 0, "now": 2, "want": 2, "set": True,
                        "kept_tighter": False, "meaning": "link loss: return"}]
    assert px4.requests == autopilot_params.PARAM_TRIES + 2  # the read's tries, set, re-read


def test_a_parameter_never_answered_fails_preflight_naming_it():
    px4 = FlakyParams({"NAV_DLL_ACT": 0}, silent=99)
    with pytest.raises(VehicleError) as err:
        asyncio.run(apply_params(px4, PARAMS, set_them=True))
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith("px4: reading PX4 parameter NAV_DLL_ACT: no answer in 3 tries")
    assert px4.requests == autopilot_params.PARAM_TRIES
    assert px4.values["NAV_DLL_ACT"] == 0


def test_a_refusal_is_not_retried():
    px4 = FlakyParams({"NAV_DLL_ACT": 0}, refused="NAV_DLL_ACT")
    with pytest.raises(CommandRejected, match="NAV_DLL_ACT"):
        asyncio.run(apply_params(px4, PARAMS, set_them=True))
    assert px4.requests == 1


CYLINDER = [AutopilotParam("GF_MAX_HOR_DIST", 168, False, "fence backstop", limit=True)]


@pytest.mark.parametrize("was, now", [(0.0, 168), (500.0, 168), (168.0, 168), (100.0, 100.0)])
def test_a_limit_is_set_where_off_or_looser_and_an_operators_tighter_one_kept(was, now):
    """PX4's cylinder fence: 0 is off and a wider one loosens nothing the mission needs,
    so both become the mission's; a tighter one the operator chose is never widened."""
    px4 = FlakyParams({"GF_MAX_HOR_DIST": was})
    (record,) = asyncio.run(apply_params(px4, CYLINDER, set_them=True))
    assert px4.values["GF_MAX_HOR_DIST"] == now == record["now"]
    assert record["set"] is (was != now)
    assert record["kept_tighter"] is (now < 168)
    if now < 168:
        assert describe_params([record]) == (
            "GF_MAX_HOR_DIST 100 (kept: tighter than the mission's 168)")


def test_a_limit_off_fails_a_read_only_check():
    px4 = FlakyParams({"GF_MAX_HOR_DIST": 0.0})
    with pytest.raises(VehicleError, match="GF_MAX_HOR_DIST = 0, needs 168"):
        asyncio.run(apply_params(px4, CYLINDER, set_them=False))
