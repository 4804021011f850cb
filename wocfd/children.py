"""Starting wocfd's own child processes (the device worker, the sim cell, the UR emulator).

``python -m wocfd.x`` in a child resolves ``wocfd`` again, starting from its working
directory: run in a checkout next to a plain ``pip install .``, the child would import the
checkout's ``wocfd/`` while the parent runs the installed one (or fail to import at all).
:func:`module_command` gives the child the parent's own import path instead, so both import
the same code.
"""

from __future__ import annotations

import os
import sys


def module_command(module: str, *args: str) -> list[str]:
    """argv for ``python -m module args`` in a child that imports what this process imports:
    the same interpreter and this process's ``sys.path`` (relative entries made absolute)."""
    path = [os.path.abspath(p) if p else os.getcwd() for p in sys.path]
    boot = ("import runpy, sys; sys.path[:] = " + repr(path) + "; "
            "runpy.run_module(" + repr(module) + ", run_name='__main__', alter_sys=True)")
    return [sys.executable, "-c", boot, *args]
