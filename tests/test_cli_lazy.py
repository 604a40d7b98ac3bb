"""``aqr-fly`` imports only the module of the command it runs; its --help lists them all."""

from __future__ import annotations

import subprocess
import sys

from aqr_field.cli import COMMANDS, build_parser

PROBE = """
import sys
from aqr_field.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
from aqr_field.cli import COMMAND_MODULES
print(sorted(m for m in COMMAND_MODULES if "aqr_field.cli." + m in sys.modules))
heavy = [m for m in ("pydantic", "cv2", "rich", "onnxruntime", "torch", "matplotlib",
                     "mavsdk", "scipy", "shapely") if m in sys.modules]
print(heavy)
"""


def _imports(argv: list[str]) -> tuple[list[str], list[str]]:
    out = subprocess.run([sys.executable, "-c", PROBE.format(argv=argv)], capture_output=True,
                         text=True, check=True).stdout.strip().splitlines()
    return eval(out[-2]), eval(out[-1])  # noqa: S307 (our own probe's printed lists)


def test_help_imports_no_subcommand_and_nothing_heavy():
    modules, heavy = _imports(["--help"])
    assert modules == []
    assert heavy == []


def test_a_command_imports_its_own_module_only():
    modules, _ = _imports(["check", "--help"])
    assert modules == ["check"]
    modules, _ = _imports(["rehearse", "--help"])
    assert modules == ["fly"]


def test_each_listed_help_line_is_the_modules_own():
    full = build_parser()
    lazy = build_parser(set())
    listed = {a.dest: a.help for a in full._subparsers._group_actions[0]._choices_actions}
    stubs = {a.dest: a.help for a in lazy._subparsers._group_actions[0]._choices_actions}
    assert list(listed) == list(COMMANDS)  # every registered command is in the table, in order
    assert stubs == listed


def test_a_mistyped_command_gets_the_nearest():
    r = subprocess.run([sys.executable, "-c", "import sys; from aqr_field.cli import main; "
                        "sys.exit(main(['chek', 'x']))"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "did you mean 'check'?" in r.stderr
