"""``aqr-fly``: one entry point, one module per subcommand.

Each subcommand module exposes ``register(subparsers)`` (adds its parser and sets
``func``) and must stay cheap to import: no torch at module level. Errors users can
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
from pathlib import Path

from aqr_field import __version__
from aqr_field.errors import AqrError, MissionError

# subcommand module names under aqr_field.cli, in the order --help lists them
COMMAND_MODULES = [
    "fly",
    "check",
    "plan",
    "train",
    "package",
    "inspect_cmd",
    "sim",
    "dataset",
    "detector",
    "report",
    "sweep",
]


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


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="aqr-fly",
        description="Fly, rehearse, train and package AQR scout + capture missions.",
        epilog="aqr-fly MISSION.yaml is short for aqr-fly fly MISSION.yaml.",
    )
    parser.add_argument("--version", action="version", version=f"aqr-fly {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"aqr_field.cli.{name}").register(subparsers)
    return parser


def _normalise_argv(argv: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """``aqr-fly missions/demo.yaml`` means ``aqr-fly fly missions/demo.yaml``.

    A first word that is neither a command nor something that looks like a mission file
    (an existing path, or a name ending in .yaml/.yml) is a mistyped command: refused
    with the nearest command rather than flown as a mission ``chek`` that does not exist.
    """
    if argv and not argv[0].startswith("-"):
        choices = list(parser._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
        word = argv[0]
        if word not in choices:
            looks_like_file = Path(word).suffix.lower() in (".yaml", ".yml") or os.path.exists(word)
            if not looks_like_file:
                close = difflib.get_close_matches(word, choices, n=1)
                hint = f"did you mean '{close[0]}'?" if close else (
                    f"commands: {', '.join(choices)}")
                parser.exit(2, f"error: aqr-fly: {word!r} is not a command or a mission file; "
                               f"{hint}\n")
            return ["fly", *argv]
    return argv


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_normalise_argv(list(sys.argv[1:] if argv is None else argv), parser))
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
