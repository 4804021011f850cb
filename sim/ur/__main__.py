"""``python -m wocfd.sim.ur``: the UR controller emulator on loopback, or ``--ctl`` one request
to a running one's control channel."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from typing import Any

from .control import UrEmulatorControl
from .controller import CONTROL_PORT, UrEmulatorOptions
from .servers import start


def load_world(scene_path: str | None) -> Any:
    """The world the emulator moves: a :class:`~wocfd.sim.world.SimWorld` of the scene file
    (None: the bundled default scene)."""
    from ..scene import default_scene, load_scene
    from ..world import SimWorld

    return SimWorld(load_scene(scene_path) if scene_path else default_scene())



def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wocfd.sim.ur",
                                description="UR controller emulator on loopback")
    p.add_argument("--host", default="127.0.0.2", help="loopback address (default 127.0.0.2)")
    p.add_argument("--scene", help="scene file (default: the bundled default scene)")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--controller-version", default=UrEmulatorOptions.controller_version)
    p.add_argument("--cycle-hz", type=float)
    p.add_argument("--tcp-offset", help="x,y,z,rx,ry,rz (m, rad): the controller's TCP")
    p.add_argument("--urcap-host", default=UrEmulatorOptions.urcap_host)
    p.add_argument("--urcap-port", type=int, default=UrEmulatorOptions.urcap_port)
    p.add_argument("--control-port", type=int, default=CONTROL_PORT)
    p.add_argument("--log-level", default="warning")
    p.add_argument("--ctl", nargs="+", metavar="WORD",
                   help="instead of serving, send one request to a running emulator's control "
                        "channel: status | reset | fault NAME on|off [freeze|drop] | "
                        "pendant load|play|stop [PROGRAM]")
    a = p.parse_args(argv)
    if a.ctl:
        return _ctl(a.host, a.control_port, a.ctl)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    opts: dict[str, Any] = {"time_scale": a.time_scale,
                            "controller_version": a.controller_version,
                            "cycle_hz": a.cycle_hz, "urcap_host": a.urcap_host,
                            "urcap_port": a.urcap_port, "control_port": a.control_port}
    if a.tcp_offset:
        opts["tcp_offset"] = tuple(float(x) for x in a.tcp_offset.split(","))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    emulator = start(load_world(a.scene), a.host, None, opts)
    print(emulator.describe(), flush=True)
    try:
        stop.wait()
    finally:
        emulator.close()
    return 0


def _ctl(host: str, port: int, words: list[str]) -> int:
    """``--ctl``: one control-channel request from the command line; prints the reply."""
    verb, rest = words[0], words[1:]
    if verb == "fault" and rest:
        request = {"name": rest[0], "on": (rest[1] if len(rest) > 1 else "on") == "on",
                   "mode": rest[2] if len(rest) > 2 else "drop"}
    elif verb == "pendant" and rest:
        request = {"action": rest[0], "program": rest[1] if len(rest) > 1 else None}
    elif verb in ("status", "reset", "ping") and not rest:
        request = {}
    else:
        print(f"unknown control request: {' '.join(words)}", file=sys.stderr)
        return 2
    try:
        with UrEmulatorControl(host, port) as ctl:
            reply = ctl.request(verb, **request)
    except (OSError, RuntimeError) as err:
        print(f"UR emulator at {host}:{port}: {err}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
