"""argparse ``type=`` parsers shared by the subcommands: a bad number is one clear line."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def whole_number(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An int of at least ``lo`` (and at most ``hi``, when given)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
        if hi is None and value < lo:
            raise argparse.ArgumentTypeError(f"must be {lo} or more, got {value}")
        if hi is not None and not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be {lo}-{hi}, got {value}")
        return value

    return parse


def number_between(lo: float, hi: float) -> Callable[[str], float]:
    """A finite float in ``[lo, hi]``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
        if not (math.isfinite(value) and lo <= value <= hi):
            raise argparse.ArgumentTypeError(f"must be between {lo:g} and {hi:g}, got {text}")
        return value

    return parse
