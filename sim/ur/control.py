"""The control channel's client and the emulator in a child process (ur_rtde's constructors hold
the GIL, so the emulator must never share an interpreter with a client)."""

from __future__ import annotations

import json
import socket
from typing import Any

from ..process import ChildProcess
from .controller import CONTROL_PORT


class UrEmulatorControl:
    """Client of the emulator's control channel (JSON lines over TCP on loopback).

    :raises RuntimeError: when the emulator reports the request as bad
    """

    def __init__(self, host: str, port: int = CONTROL_PORT, timeout_s: float = 5.0):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.file = self.sock.makefile("rwb")

    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        self.file.write(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
        self.file.flush()
        line = self.file.readline()
        if not line:
            raise ConnectionError("the UR emulator closed its control channel")
        reply = json.loads(line)
        if not reply.pop("ok", False):
            raise RuntimeError(f"UR emulator: {reply.get('error')}")
        return reply

    def status(self) -> dict[str, Any]:
        return self.request("status")

    def fault(self, name: str, on: bool = True, mode: str = "drop") -> None:
        self.request("fault", name=name, on=on, mode=mode)

    def reset(self) -> None:
        self.request("reset")

    def events(self, since: int = 0) -> list[dict[str, Any]]:
        return self.request("events", since=since)["events"]

    def last_event(self) -> int:
        return self.request("events", since=1 << 62)["last"]

    def tcp_offset(self, value: list[float]) -> None:
        self.request("tcp_offset", value=list(value))

    def time_scale(self, value: float) -> None:
        self.request("time_scale", value=value)

    def pendant(self, action: str, program: str | None = None) -> str:
        return self.request("pendant", action=action, program=program)["reply"]

    def close(self) -> None:
        try:
            self.file.close()
        finally:
            self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class UrEmulatorProcess:
    """``python -m wocfd.sim.ur`` in its own process (ur_rtde's constructors hold the
    GIL, so the emulator must never share an interpreter with a client); ready once its
    control channel answers."""

    def __init__(self, host: str, scene: str | None = None, *, time_scale: float = 1.0,
                 extra_args: tuple[str, ...] = (), start_timeout_s: float = 15.0):
        self.host = host
        args = ["--host", host, "--time-scale", str(time_scale), *extra_args]
        if scene:
            args += ["--scene", scene]
        self.control_port = CONTROL_PORT
        for i, a in enumerate(extra_args):
            if a == "--control-port":
                self.control_port = int(extra_args[i + 1])
        self.control: UrEmulatorControl | None = None
        self.child = ChildProcess.module("wocfd.sim.ur", *args)
        self.proc = self.child.proc
        self.child.wait_ready(self._answers, start_timeout_s, f"UR emulator on {host}")

    def _answers(self) -> bool:
        try:
            control = UrEmulatorControl(self.host, self.control_port, timeout_s=5.0)
        except OSError:
            return False
        try:
            control.request("ping")
        except OSError:
            control.close()
            return False
        self.control = control
        return True

    def close(self) -> None:
        if self.control is not None:
            self.control.close()
        self.child.stop(timeout_s=5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
