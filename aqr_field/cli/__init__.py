"""``aqr-fly``: one entry point, one module per subcommand.

Each subcommand module exposes ``register(subparsers)`` (adds its parser and sets
``func``); only the module of the command given is imported (``COMMANDS``), so no torch
at module level and ``aqr-fly --help`` imports none of them. Errors users can
cause are ``AqrError``; they are printed as one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import sys
import typing
from collections.abc import Collection
from pathlib import Path

from aqr_field import __version__
from aqr_field.errors import AqrError, MissionError

# command -> (its module under aqr_field.cli, the line ``aqr-fly --help`` lists), in the
# order --help lists them. Only the module of the command given is imported: the others
# cost seconds of imports (pydantic, OpenCV, rich, onnxruntime) that a --help or a
# `check` does not need. tests/test_cli_lazy.py holds each line to its module's own help.
COMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("fly", "fly a mission with the backends it names"),
    "rehearse": ("fly", "rehearse a mission end to end in simulation"),
    "check": ("check", "validate a mission file and print its summary and flight estimate"),
    "plan": ("plan", "export the scout route as a QGroundControl .plan and GeoJSON"),
    "train": ("train", "train scout and capture policies in the headless plantation simulator"),
    "package": ("package", "bundle a trained Q-table + capture network into a verified .aqrpkg"),
    "keygen": ("package", "create an Ed25519 key pair for signing packages"),
    "inspect": ("inspect_cmd", "verify a policy package and show its Q-table, greedy actions "
                               "and network"),
    "sim": ("sim", "run the built-in simulator as MAVLink autopilots (for MAVSDK, QGC)"),
    "dataset": ("dataset", "check, curate (Table III splits), summarise or preview a YOLO "
                           "dataset"),
    "detector": ("detector", "train the default scout detector (ONNX) or score a detector on "
                             "a dataset"),
    "export": ("export", "write the run's sick plants (row, plant, lat/lon, photos) as CSV, "
                         "KML, GeoPackage or GeoJSON"),
    "report": ("report", "write one self-contained HTML report of a mission or training run"),
    "sweep": ("sweep", "run a grid of trials (train, detector-train, eval, fly) on Ray or locally"),
}
COMMAND_MODULES = list(dict.fromkeys(module for module, _ in COMMANDS.values()))


class OneLineParser(argparse.ArgumentParser):
    """argparse with errors as one line (``error: aqr-fly check: ...``), exit status 2.

    argparse prints the whole usage before its message; the usage is one ``--help``
    away, so the error is the line a user needs. An unknown choice gets the nearest
    valid one, as mission keys do.
    """

    def error(self, message: str) -> typing.NoReturn:
        m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
        if m:
            choices = [c.strip().strip("'") for c in m.group(2).split(",")]
            close = difflib.get_close_matches(m.group(1), choices, n=1)
            if close:
                message += f"; did you mean '{close[0]}'?"
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def build_parser(commands: Collection[str] | None = None) -> argparse.ArgumentParser:
    """The ``aqr-fly`` parser: every subcommand in full (``commands`` None), or the
    modules of ``commands`` in full and the others as their help line only."""
    parser = OneLineParser(
        prog="aqr-fly",
        description="Fly, rehearse, train and package AQR scout + capture missions.",
        epilog="aqr-fly MISSION.yaml is short for aqr-fly fly MISSION.yaml.",
    )
    parser.add_argument("--version", action="version", version=f"aqr-fly {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = set(COMMAND_MODULES) if commands is None else {COMMANDS[c][0] for c in commands}
    registered: set[str] = set()
    for name, (module, help_line) in COMMANDS.items():
        if module not in wanted:
            subparsers.add_parser(name, help=help_line, add_help=False)
        elif module not in registered:
            importlib.import_module(f"aqr_field.cli.{module}").register(subparsers)
            registered.add(module)
    return parser


def _normalise_argv(argv: list[str]) -> list[str]:
    """``aqr-fly missions/demo.yaml`` means ``aqr-fly fly missions/demo.yaml``.

    A first word that is neither a command nor something that looks like a mission file
    (an existing path, or a name ending in .yaml/.yml) is a mistyped command: refused
    with the nearest command rather than flown as a mission ``chek`` that does not exist.
    """
    if argv and not argv[0].startswith("-"):
        word = argv[0]
        if word not in COMMANDS:
            looks_like_file = Path(word).suffix.lower() in (".yaml", ".yml") or os.path.exists(word)
            if not looks_like_file:
                close = difflib.get_close_matches(word, list(COMMANDS), n=1)
                hint = f"did you mean '{close[0]}'?" if close else (
                    f"commands: {', '.join(COMMANDS)}")
                sys.stderr.write(f"error: aqr-fly: {word!r} is not a command or a mission "
                                 f"file; {hint}\n")
                sys.exit(2)
            return ["fly", *argv]
    return argv


def main(argv: list[str] | None = None) -> int:
    words = _normalise_argv(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser({words[0]} if words and words[0] in COMMANDS else set())
    args = parser.parse_args(words)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except MissionError as err:
        for line in err.problems:
            print(f"error: {line}", file=sys.stderr)
        return 2
    except AqrError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`aqr-fly check --json | head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
