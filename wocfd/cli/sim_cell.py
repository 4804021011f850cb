"""``wocfd sim-cell``: a simulated robot cell on loopback (the command of :mod:`wocfd.sim.cell`,
which also runs on its own as ``python -m wocfd.sim.cell``)."""

from __future__ import annotations

from ..sim import cell


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sim-cell", help="run a simulated cell (controller emulator + camera stream) on loopback",
        description=cell.__doc__.split("\n\n")[0])
    cell.add_arguments(p)
    p.set_defaults(func=cell.run)
