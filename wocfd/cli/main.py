"""The ``wocfd`` command line.

Each subcommand lives in its own module of ``wocfd.cli`` with ``register(subparsers)``, which
adds its parser and sets ``func`` to a callable taking the parsed arguments and returning the
exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .. import __version__
from ..errors import WocfdError

#: modules providing subcommands, in the order ``wocfd --help`` lists them
SUBCOMMAND_MODULES = [
    "wocfd.cli.calibrate",
    "wocfd.cli.bench",
    "wocfd.cli.cameras",
    "wocfd.cli.snapshot",
    "wocfd.cli.replay",
    "wocfd.cli.sim_cell",
    "wocfd.cli.serve",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wocfd", description=__doc__.splitlines()[0].rstrip("."))
    parser.add_argument("--version", action="version", version=f"wocfd {__version__}")
    parser.add_argument("--log-level", default=None,
                        choices=["debug", "info", "warning", "error"],
                        help="log level of messages on stderr (default: warning; "
                             "serve: the config's log_level)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=(args.log_level or "warning").upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    _one_opencv_thread()
    try:
        return int(args.func(args) or 0)
    except WocfdError as err:
        print(f"wocfd {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"wocfd {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): nothing to report
        sys.stderr.close()
        return 141


def _one_opencv_thread() -> None:
    """OpenCV's worker threads buy nothing on wocfd's image sizes and cost 1-2 ms of CPU per
    frame (docs/benchmarks.md, Vision); a process-wide setting, so the application sets it."""
    try:
        import cv2
    except ImportError:  # pragma: no cover - cv2 is a dependency
        return
    cv2.setNumThreads(1)
