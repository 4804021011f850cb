"""The contract suite: the same tests against every robot plugin, each through its controller.

Adding a plugin is one file: ``plugin_<name>.py`` here, defining a
:class:`target_base.ContractTarget` subclass and a module-scoped fixture ``contract_<name>``
that yields one (starting its emulator and stopping it afterwards), and ``<name>`` appended to
``PLUGINS`` below. The suite then runs every test of ``test_robot_contract.py`` against it.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))          # for ``from target_base import ...`` in plugin files

#: plugins the suite runs against, in order; each needs a ``contract_<name>`` fixture
PLUGINS = ["sim", "ur_rtde", "modbus", "itri7a6"]


def _load_plugin_fixtures() -> None:
    for path in sorted(HERE.glob("plugin_*.py")):
        spec = importlib.util.spec_from_file_location(f"wocfd_contract_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        for name in dir(module):
            if name.startswith("contract_"):
                globals()[name] = getattr(module, name)


_load_plugin_fixtures()


@pytest.fixture(scope="module", params=PLUGINS)
def contract(request):
    """The target of one plugin (its emulator runs for the whole module)."""
    target = request.getfixturevalue(f"contract_{request.param}")
    cache: dict = {}
    target._contract_robot_cache = cache
    yield target
    if cache.get("robot") is not None:
        cache.pop("robot").close()


def _healthy(robot) -> bool:
    if not robot.connected:
        return False
    try:
        return robot.state().fault is None
    except Exception:  # noqa: BLE001 (any failure to read the state means: start afresh)
        return False


@pytest.fixture
def robot(contract):
    """A connected, fault-free robot of the target. Connecting and closing is slow for some
    drivers (ur_rtde sleeps 0.5 s per interface on disconnect), so a robot that is still
    healthy after a test is handed to the next one."""
    cache = contract._contract_robot_cache
    contract.reset()
    r = cache.get("robot")
    if r is None or not _healthy(r):
        if r is not None:
            r.close()
        r = cache["robot"] = contract.make_robot()
    r.connect()
    yield r
    contract.reset()
    if not _healthy(r):
        cache.pop("robot", None)
        r.close()
