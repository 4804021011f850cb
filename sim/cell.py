"""``wocfd sim-cell``: a simulated robot cell on loopback, in the foreground.

One process runs a scene's world, one controller emulator moving its robot (``ur``, ``modbus``
or ``itri7a6``) and the camera's view as an MJPEG stream, so that ``wocfd calibrate`` and
``wocfd serve`` can run against it exactly as against a real cell (``examples/*-sim-cell.yaml``)::

    wocfd sim-cell ur --scene paper-table2 --host 127.0.0.5 --time-scale 10

Emulators plug in through :data:`EMULATORS`: a kind maps to ``module:function`` and a default
port; the function is called as ``start(world, host, port, options)`` and returns a handle with
``close()`` (and ``describe()`` for the start-up line). Ctrl-C or SIGTERM stops it cleanly.

A controller cannot tell when wocfd starts a calibration, so the world here cannot either:
SIGUSR1 says a new run begins (``kill -USR1 PID`` between two runs), and the camera mount moves
as the scene says (``camera.drift_per_run``, ``camera.bumps``; docs/scenes.md), with one line
saying by how much.
"""

from __future__ import annotations

import argparse
import importlib
import ipaddress
import math
import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml

from wocfd.errors import ConfigError
from wocfd.plugins import missing_module_hint

from .process import ChildProcess


@dataclass(frozen=True)
class EmulatorEntry:
    """Where an emulator's start function lives and the port it listens on by default."""

    target: str                 # "module:function"
    default_port: int | None    # None: the emulator's ports are fixed (UR)
    summary: str


#: kind -> emulator; ``start(world, host, port, options) -> handle with close()``
EMULATORS: dict[str, EmulatorEntry] = {
    "ur": EmulatorEntry("wocfd.sim.ur.servers:start", None,
                        "UR controller for ur_rtde (RTDE 30004, dashboard 29999, script 30003)"),
    "modbus": EmulatorEntry("wocfd.sim.modbus_emulator:start", 1502,
                            "Modbus/TCP controller by the docs/modbus.md register map"),
    "itri7a6": EmulatorEntry("wocfd.sim.itri_emulator:start", 4000,
                             "ITRI 7A6 controller (RAS command dialect over TCP)"),
}

DEFAULT_HOST = "127.0.0.5"
DEFAULT_STREAM_PORT = 8080


def start_emulator(kind: str, world: Any, host: str, port: int | None,
                   options: dict[str, Any]) -> Any:
    """Start emulator ``kind`` serving ``world``.

    :raises ConfigError: unknown kind, or its module is not installed
    """
    entry = EMULATORS.get(kind)
    if entry is None:
        raise ConfigError("sim-cell", "kind", f"unknown emulator {kind!r} "
                          f"(known: {', '.join(EMULATORS)})")
    module_name, function = entry.target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        why = (f"needs {missing_module_hint(err)}" if isinstance(err, ModuleNotFoundError)
               else f"is not available: {err}")
        raise ConfigError("sim-cell", "kind", f"the {kind} emulator ({module_name}) {why}") \
            from err
    return getattr(module, function)(world, host, port if port is not None else
                                     entry.default_port, options)


def start_camera_stream(world: Any, host: str, port: int, fps: float) -> Any:
    """The world's camera view as MJPEG over HTTP (``wocfd.sim.stream``)."""
    from wocfd.sim.stream import start_stream

    return start_stream(world, host=host, port=port, fps=fps)


def _parse_options(pairs: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ConfigError("sim-cell", "--option", f"expected KEY=VALUE, got {pair!r}")
        out[key.strip()] = yaml.safe_load(text)
    return out


def _loopback(host: str) -> str:
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ConfigError("sim-cell", "--host", f"the sim cell listens on loopback only "
                          f"(127.0.0.N), not {host!r}")
    return host


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", choices=sorted(EMULATORS), help="which controller to emulate")
    p.add_argument("--scene", help="scene file (default: the bundled default scene)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"loopback address to serve on (default {DEFAULT_HOST})")
    p.add_argument("--port", type=int, help="emulator port (modbus, itri7a6; UR ports are fixed)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="robot seconds per wall second while moving (default 1)")
    p.add_argument("--stream-port", type=int, default=DEFAULT_STREAM_PORT,
                   help=f"port of the MJPEG camera stream (default {DEFAULT_STREAM_PORT})")
    p.add_argument("--fps", type=float, default=15.0, help="camera stream rate (default 15)")
    p.add_argument("--no-stream", action="store_true", help="run the emulator only")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="an emulator option (YAML value), repeatable")


def run(args) -> int:
    from .scene import default_scene, load_scene
    from .world import SimWorld

    host = _loopback(args.host)
    if not args.time_scale > 0.0:
        raise ConfigError("sim-cell", "--time-scale", "must be positive")
    options = {"time_scale": args.time_scale, **_parse_options(args.option)}
    scene = load_scene(args.scene) if args.scene else default_scene()
    world = SimWorld(scene)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                      signal.SIGTERM)}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: new_run(world))
    handles: list[Any] = []
    try:
        emulator = start_emulator(args.kind, world, host, args.port, options)
        handles.append(emulator)
        describe = getattr(emulator, "describe", None)
        print(f"sim-cell: scene {scene.source}", flush=True)
        print(f"sim-cell: {describe() if describe else emulator}", flush=True)
        if not args.no_stream:
            stream = start_camera_stream(world, host, args.stream_port, args.fps)
            handles.append(stream)
            print(f"sim-cell: camera stream {stream.url}", flush=True)
        print("sim-cell: ready (Ctrl-C or SIGTERM stops it)", flush=True)
        stop.wait()
        print("sim-cell: stopping", flush=True)
    finally:
        for handle in reversed(handles):
            handle.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def new_run(world: Any) -> None:
    """SIGUSR1: a new calibration run begins; the mount moves as the scene says."""
    from wocfd import geometry

    before = world.truth.flange_T_camera
    world.next_run()
    step = geometry.invert(before) @ world.truth.flange_T_camera
    print(f"sim-cell: run {world.runs}: the camera mount moved "
          f"{float(np.linalg.norm(step[:3, 3])):.3f} mm, "
          f"{math.degrees(geometry.rotation_angle(step[:3, :3])):.3f} deg", flush=True)


class SimCellProcess:
    """``python -m wocfd.sim.cell ARGS`` as a child process, for tests and benchmarks: waits for
    the ready line (``lines`` holds the start-up output); ``stream_url`` is the camera stream's
    URL when it runs one. ``stop()`` sends SIGTERM and returns the exit code."""

    def __init__(self, *args: str, start_timeout_s: float = 30.0):
        self.lines: list[str] = []
        self.child = ChildProcess.module("wocfd.sim.cell", *args)
        self.proc = self.child.proc
        self.child.wait_ready(self._ready_line, start_timeout_s, "sim-cell",
                              output=lambda: "\n".join(self.lines) + self.child.stderr_text())
        urls = [line.split()[-1] for line in self.lines if line.startswith("sim-cell: camera")]
        self.stream_url = urls[0] if urls else None

    def _ready_line(self) -> bool:
        line = self.proc.stdout.readline()
        if line:
            self.lines.append(line.rstrip("\n"))
        return bool(line) and line.startswith("sim-cell: ready")

    @property
    def rest(self) -> str:
        """What it printed after the ready line, once stopped."""
        return self.child.rest

    def stop(self, sig: int = signal.SIGTERM) -> int:
        return self.child.stop(sig)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """``python -m wocfd.sim.cell``: the same command without the rest of the CLI."""
    p = argparse.ArgumentParser(prog="python -m wocfd.sim.cell",
                                description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except ConfigError as err:
        print(f"sim-cell: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
