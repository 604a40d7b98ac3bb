"""The rich console every subcommand prints through: terminal width, or wide when piped.

rich falls back to 80 columns when stdout is not a terminal, so ``aqr-fly check | less``
or a CI log wrapped every table; piped output gets ``PIPED_WIDTH`` columns instead
(``COLUMNS`` still wins when set).
"""

from __future__ import annotations

import os
import sys
from typing import Any

from rich.console import Console

__all__ = ["PIPED_WIDTH", "make_console"]

PIPED_WIDTH = 160


def make_console(stderr: bool = False, **kwargs: Any) -> Console:
    """A ``rich.console.Console`` for stdout (or stderr) at the width described above."""
    stream = sys.stderr if stderr else sys.stdout
    piped = not (hasattr(stream, "isatty") and stream.isatty())
    if piped and "COLUMNS" not in os.environ and "width" not in kwargs:
        kwargs["width"] = PIPED_WIDTH
    return Console(stderr=stderr, **kwargs)
