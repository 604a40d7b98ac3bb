"""Training without the [train] extra: one line naming the install command, exit 2, no folder.

A venv without torch or onnx is shown by blocking their import (``sys.modules[name] =
None``, which an import of the name, and ``find_spec``, then treat as absent): this
venv has them installed for the other tests.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

PROBE = ("import sys\n"
         "for name in {blocked!r}: sys.modules[name] = None\n"
         "from aqr_field.cli import main\n"
         "sys.exit(main({argv!r}))\n")


def _run(blocked, argv):
    return subprocess.run([sys.executable, "-c", PROBE.format(blocked=blocked, argv=argv)],
                          capture_output=True, text=True)


@pytest.mark.parametrize("blocked, argv, missing", [
    (["torch"], ["train", "--episodes", "1", "--out", "{out}"], "torch"),
    (["torch", "onnx"], ["detector", "train", "{data}", "--out", "{out}/m.onnx", "--run-dir",
                         "{out}"], "torch and onnx"),
    (["onnx"], ["detector", "train", "{data}", "--out", "{out}/m.onnx", "--run-dir", "{out}"],
     "onnx"),
])
def test_training_without_the_extra_is_one_line_exit_2_and_no_folder(tmp_path, blocked, argv,
                                                                      missing):
    out = tmp_path / "run"
    argv = [a.format(out=out, data=tmp_path / "data") for a in argv]
    r = _run(blocked, argv)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert f"needs {missing}, which" in r.stderr
    assert "pip install -e '.[train]'" in r.stderr
    assert not out.exists()
    # the retry, once installed, is not refused for a folder the failure left
    assert list(tmp_path.iterdir()) == []
