"""Whether the ``[train]`` extra (torch, onnx) is installed, asked before a training run starts.

Flight needs neither, so a field laptop's venv may lack them: training then stops with
one line naming the install command, before it makes a run folder, instead of a
``ModuleNotFoundError`` traceback after it.
"""

from __future__ import annotations

import importlib.util

from aqr_field.errors import AqrError

__all__ = ["require_train_extra", "INSTALL_HINT"]

INSTALL_HINT = "pip install -e '.[train]'"


def require_train_extra(what: str, modules: tuple[str, ...] = ("torch",)) -> None:
    """Raise ``AqrError`` naming ``what`` and the install command if a module is missing.

    ``importlib.util.find_spec`` looks the modules up without importing them.
    """
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        verb = "is" if len(missing) == 1 else "are"
        raise AqrError(f"{what} needs {' and '.join(missing)}, which {verb} not installed: "
                       f"{INSTALL_HINT} (the [train] extra; flying needs neither)")
