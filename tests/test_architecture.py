"""The import rules of the package, checked on the source (every import statement, including
the ones inside functions, and ``importlib.import_module("literal")``):

- only the command line (``wocfd/cli/``) may import the simulator (``wocfd.sim``), the drivers
  (``wocfd.drivers``) or a vendor library; the core reaches devices through plugin entry points;
- the emulators (``sim/``) are written from the protocol documents, not from the drivers: no
  import from ``wocfd.drivers``;
- the package has no import cycle.

Known violations that another change removes are listed below with the reason; each entry must
still be a violation (a stale entry fails), so it is dropped the moment the fix lands.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: source directory -> the package it installs as (pyproject.toml, [tool.setuptools.package-dir])
SOURCE_DIRS = {"wocfd": "wocfd", "sim": "wocfd.sim", "drivers": "wocfd.drivers"}

#: top-level names of the vendor libraries (ur-rtde installs several modules)
VENDOR_MODULES = ("ur_rtde", "rtde_control", "rtde_receive", "rtde_io", "dashboard_client",
                  "script_client", "pymodbus", "serial", "asyncua")

#: importer -> imported, tolerated (none left: every emulator is written from docs/ alone)
KNOWN_SIM_TO_DRIVERS: set[tuple[str, str]] = set()

#: import cycles tolerated until their fix lands (none left: calibration/run.py broke the last)
KNOWN_CYCLES: set[frozenset[str]] = set()


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    parts = [SOURCE_DIRS[rel.parts[0]], *rel.parts[1:]]
    parts[-1] = parts[-1].removesuffix(".py")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_files() -> dict[str, Path]:
    files = {}
    for directory in SOURCE_DIRS:
        for path in sorted((ROOT / directory).rglob("*.py")):
            files[module_name(path)] = path
    return files


FILES = source_files()


def imports_of(module: str, path: Path) -> set[str]:
    """Every module ``module`` imports anywhere in its file, absolute names; ``from P import n``
    counts as ``P.n`` when that is a module of the package, else as ``P``."""
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[:len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in FILES else target)
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            found.add(node.args[0].value)
    return found - {"__future__"}


IMPORTS = {module: imports_of(module, path) for module, path in FILES.items()}


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def is_vendor(name: str) -> bool:
    return any(within(name, vendor) for vendor in VENDOR_MODULES)


def test_the_source_tree_is_what_the_rules_expect():
    # a rule checking nothing passes for the wrong reason
    assert {"wocfd.cli.main", "wocfd.worker", "wocfd.sim.world", "wocfd.drivers.ur"} <= set(FILES)
    # function-level imports are seen
    assert "wocfd.drivers.v4l2_devices" in IMPORTS["wocfd.cli.cameras"]
    assert "rtde_control" in IMPORTS["wocfd.drivers.ur"]


def test_only_the_command_line_imports_sim_drivers_or_vendor_libraries():
    core = [m for m in FILES if within(m, "wocfd") and not within(m, "wocfd.sim")
            and not within(m, "wocfd.drivers") and not within(m, "wocfd.cli")]
    bad = sorted(f"{m} imports {name}" for m in core for name in IMPORTS[m]
                 if within(name, "wocfd.sim") or within(name, "wocfd.drivers") or is_vendor(name))
    assert not bad, "only wocfd/cli/ may import these (plugins load by entry point):\n" + \
        "\n".join(bad)


def test_emulators_do_not_import_the_drivers():
    found = {(m, name) for m in FILES if within(m, "wocfd.sim") for name in IMPORTS[m]
             if within(name, "wocfd.drivers")}
    assert sorted(found - KNOWN_SIM_TO_DRIVERS) == [], \
        "an emulator implements the protocol from docs/, not from the driver's code"
    assert sorted(KNOWN_SIM_TO_DRIVERS - found) == [], \
        "fixed: drop these entries from KNOWN_SIM_TO_DRIVERS"


def import_cycles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: set[frozenset[str]] = set()

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.add(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_the_cycle_finder_finds_a_cycle_through_three_modules():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set()}
    assert import_cycles(graph) == {frozenset("abc")}


def test_the_package_has_no_import_cycle():
    graph = {m: {name for name in IMPORTS[m] if name in FILES and name != m} for m in FILES}
    found = import_cycles(graph)
    assert sorted(map(sorted, found - KNOWN_CYCLES)) == [], "import cycles in the package"
    assert sorted(map(sorted, KNOWN_CYCLES - found)) == [], "fixed: drop these from KNOWN_CYCLES"


def test_the_core_needs_no_command_module():
    # the device worker once took its logging set-up from the serve command
    bad = sorted(f"{m} imports {name}" for m in FILES if not within(m, "wocfd.cli")
                 and m != "wocfd.__main__" for name in IMPORTS[m] if within(name, "wocfd.cli"))
    assert not bad, "\n".join(bad)


def test_every_source_folder_is_a_listed_package():
    # a folder setuptools finds but pyproject.toml does not list is left out of the wheel, with a
    # 'package would be ignored' warning on every install (scenes/ and web/static/ were)
    tomllib = pytest.importorskip("tomllib")
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    folders = {module_name(folder / "__init__.py") for directory in SOURCE_DIRS
               for folder in [ROOT / directory, *(ROOT / directory).rglob("*")]
               if folder.is_dir() and folder.name != "__pycache__"}
    assert sorted(folders - listed) == []
