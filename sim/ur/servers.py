"""The sockets of the UR controller emulator: RTDE (30004), dashboard (29999), script port
(30003), the External Control URCap's request to the PC, and the JSON-lines control channel,
all serving one :class:`~.controller.UrController`."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wocfd import geometry
from wocfd.errors import ConfigError

from . import rtde_wire as wire
from .controller import (DASHBOARD_PORT, PROGRAM_RE, RTDE_PORT, SCRIPT_PORT, UrController,
                         UrEmulatorOptions)

log = logging.getLogger(__name__)


class _Listener:
    """A listening socket with an accept thread; ``stop`` closes it (new connections refused)."""

    def __init__(self, host: str, port: int, on_connection: Callable[[socket.socket], None],
                 name: str):
        self.host, self.port, self.name = host, port, name
        self.on_connection = on_connection
        self.sock: socket.socket | None = None
        self.thread: threading.Thread | None = None

    def start(self) -> None:
        if self.sock is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(8)
        s.settimeout(0.1)
        self.sock = s
        self.thread = threading.Thread(target=self._accept, args=(s,), daemon=True,
                                       name=f"ur-emu-{self.name}-accept")
        self.thread.start()

    def _accept(self, s: socket.socket) -> None:
        while self.sock is s:
            try:
                conn, _ = s.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.on_connection(conn)

    def stop(self) -> None:
        s, self.sock = self.sock, None
        if s is not None:
            s.close()
        if self.thread is not None:
            self.thread.join(timeout=1.0)
            self.thread = None


def _close_socket(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()


@dataclass
class _RtdeSession:
    sock: socket.socket
    number: int
    out_names: list[str] = field(default_factory=list)
    out_types: list[str] = field(default_factory=list)
    getters: list[Callable[[dict[str, Any]], Any]] = field(default_factory=list)
    period_s: float = 0.0
    next_send: float = 0.0
    started: bool = False
    inputs: list[tuple[list[str], list[str]]] = field(default_factory=list)
    closed: bool = False
    send_lock: threading.Lock = field(default_factory=threading.Lock)


class UrEmulator:
    """The emulated controller on its sockets. ``close()`` stops everything it started."""

    def __init__(self, world: Any, host: str, options: UrEmulatorOptions | None = None):
        self.options = options or UrEmulatorOptions()
        self.host = host
        self.controller = UrController(world, self.options)
        self._sessions: list[_RtdeSession] = []
        self._peers: list[socket.socket] = []     # dashboard and script connections
        self._register_owner: dict[str, _RtdeSession] = {}
        self._conn_numbers = {"rtde": 0, "dashboard": 0, "script": 0}
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ur_listeners = [
            _Listener(host, RTDE_PORT, self._serve_rtde, "rtde"),
            _Listener(host, DASHBOARD_PORT, self._serve_dashboard, "dashboard"),
            _Listener(host, SCRIPT_PORT, self._serve_script, "script"),
        ]
        self._control_listener = _Listener(host, self.options.control_port,
                                           self._serve_control, "control")
        self._dropped = False
        self._lost_sync_lock = threading.Lock()

    @property
    def endpoints(self) -> dict[str, str]:
        h = self.host
        return {"rtde": f"{h}:{RTDE_PORT}", "dashboard": f"{h}:{DASHBOARD_PORT}",
                "script": f"{h}:{SCRIPT_PORT}", "control": f"{h}:{self.options.control_port}"}

    def describe(self) -> str:
        e = self.endpoints
        return (f"UR controller emulator (software {self.options.controller_version}, for "
                f"ur_rtde 1.6.5) on {self.host}: RTDE {RTDE_PORT}, dashboard {DASHBOARD_PORT}, "
                f"script {SCRIPT_PORT}, control {e['control']}")

    def start(self) -> UrEmulator:
        try:
            self._control_listener.start()
            for listener in self._ur_listeners:
                listener.start()
        except OSError:
            self.close()
            raise
        self._spawn(self._tick_loop, "tick")
        return self

    def _spawn(self, target, name, *args) -> threading.Thread:
        t = threading.Thread(target=target, args=args, daemon=True, name=f"ur-emu-{name}")
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        return t

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        self._control_listener.stop()
        for listener in self._ur_listeners:
            listener.stop()
        self._drop_connections()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # the controller cycle
    def _tick_loop(self) -> None:
        period = 1.0 / self.options.cycle
        c = self.controller
        next_tick = time.monotonic()
        while not self._closing.is_set():
            now = time.monotonic()
            out: list[tuple[_RtdeSession, bytes]] = []
            self._sync_lost_state()
            with c.lock:
                c.step(now)
                if self.controller.external_control_pending:
                    self.controller.external_control_pending = False
                    self._spawn(self._urcap_request, "urcap")
                if c.lost is None:
                    due = [s for s in self._sessions if s.started and now >= s.next_send]
                    if due:
                        sample = c.sample(now)
                        for s in due:
                            s.next_send = max(s.next_send + s.period_s, now)
                            values = [g(sample) for g in s.getters]
                            out.append((s, wire.frame(wire.DATA_PACKAGE, wire.pack_values(
                                1, s.out_types, values))))
            for s, data in out:
                self._send(s, data)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -0.1:
                next_tick = time.monotonic()   # fell behind (a loaded machine): do not race
            elif delay > 0:
                time.sleep(delay)

    def _sync_lost_state(self) -> None:
        """Open or close the UR ports when the controller_lost switch changes (called without
        the controller lock: the accept threads take it)."""
        with self._lost_sync_lock:
            self._sync_lost_state_locked()

    def _sync_lost_state_locked(self) -> None:
        lost = self.controller.lost
        if lost is not None and not self._dropped:
            self._dropped = True
            for listener in self._ur_listeners:
                listener.stop()
            if lost == "drop":
                self._drop_connections()
        elif lost is None and self._dropped:
            self._dropped = False
            for listener in self._ur_listeners:
                listener.start()

    def _drop_connections(self) -> None:
        with self.controller.lock:
            sessions, self._sessions = self._sessions, []
            peers, self._peers = self._peers, []
            self._register_owner.clear()
        for s in sessions:
            s.closed = True
            _close_socket(s.sock)
        for p in peers:
            _close_socket(p)

    def _send(self, s: _RtdeSession, data: bytes) -> None:
        if s.closed:
            return
        try:
            with s.send_lock:
                s.sock.sendall(data)
        except OSError:
            self._end_session(s)

    def _end_session(self, s: _RtdeSession) -> None:
        with self.controller.lock:
            if s in self._sessions:
                self._sessions.remove(s)
            for name in [n for n, owner in self._register_owner.items() if owner is s]:
                del self._register_owner[name]
            s.closed = True
        _close_socket(s.sock)

    def _next_number(self, port: str) -> int:
        with self.controller.lock:
            self._conn_numbers[port] += 1
            return self._conn_numbers[port]

    # RTDE
    def _serve_rtde(self, sock: socket.socket) -> None:
        s = _RtdeSession(sock, self._next_number("rtde"))
        with self.controller.lock:
            self._sessions.append(s)
            self.controller.record(port="rtde", conn=s.number, event="connect")
        self._spawn(self._rtde_reader, f"rtde-{s.number}", s)

    def _rtde_reader(self, s: _RtdeSession) -> None:
        c = self.controller
        buf = bytearray()
        try:
            while not s.closed:
                data = s.sock.recv(65536)
                if not data:
                    break
                with c.lock:
                    c.received["rtde"] += len(data)   # counted even when lost: nothing may
                    if c.lost is not None:            # be sent on stale state either
                        continue                      # a lost controller hears nothing
                buf += data
                for kind, payload in wire.split_messages(buf):
                    reply = self._rtde_message(s, kind, payload)
                    if reply is not None:
                        self._send(s, reply)
        except (OSError, wire.WireError) as err:
            log.debug("RTDE connection %d: %s", s.number, err)
        with c.lock:
            c.record(port="rtde", conn=s.number, event="disconnect")
        self._end_session(s)

    def _rtde_message(self, s: _RtdeSession, kind: int, payload: bytes) -> bytes | None:
        c = self.controller
        name = wire.MESSAGE_NAMES.get(kind, f"0x{kind:02x}")
        with c.lock:
            if kind == wire.REQUEST_PROTOCOL_VERSION:
                (version,) = struct.unpack(">H", payload[:2])
                c.record(port="rtde", conn=s.number, msg=name, protocol=version)
                return wire.frame(kind, struct.pack(">B", 1 if version in (1, 2) else 0))
            if kind == wire.GET_URCONTROL_VERSION:
                c.record(port="rtde", conn=s.number, msg=name)
                return wire.frame(kind, struct.pack(">IIII", *self.options.version))
            if kind == wire.SETUP_OUTPUTS:
                (freq,) = struct.unpack(">d", payload[:8])
                names = wire.parse_names(payload[8:])
                types = [wire.OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
                c.record(port="rtde", conn=s.number, msg=name, frequency=freq, names=names)
                if "NOT_FOUND" not in types:
                    s.out_names, s.out_types = names, types
                    s.getters = [c.getter(n, t) for n, t in zip(names, types)]
                    rate = min(freq, self.options.cycle) if freq > 0 else self.options.cycle
                    s.period_s = 1.0 / rate
                return wire.frame(kind, struct.pack(">B", 1) + ",".join(types).encode())
            if kind == wire.SETUP_INPUTS:
                names = wire.parse_names(payload)
                types = []
                for n in names:
                    owner = self._register_owner.get(n)
                    if n not in wire.INPUT_TYPES:
                        types.append("NOT_FOUND")
                    elif owner is not None and owner is not s and not owner.closed:
                        types.append("IN_USE")
                    else:
                        types.append(wire.INPUT_TYPES[n])
                ok = not any(t in ("NOT_FOUND", "IN_USE") for t in types)
                recipe_id = 0
                if ok:
                    s.inputs.append((names, types))
                    recipe_id = len(s.inputs)
                    for n in names:
                        self._register_owner[n] = s
                c.record(port="rtde", conn=s.number, msg=name, recipe=recipe_id, names=names,
                         refused=[n for n, t in zip(names, types) if t in ("IN_USE",
                                                                           "NOT_FOUND")])
                return wire.frame(kind, struct.pack(">B", recipe_id) + ",".join(types).encode())
            if kind == wire.START:
                ok = bool(s.out_names)
                s.started = ok
                s.next_send = time.monotonic()
                c.record(port="rtde", conn=s.number, msg=name, ok=ok)
                return wire.frame(kind, struct.pack(">B", 1 if ok else 0))
            if kind == wire.PAUSE:
                s.started = False
                c.record(port="rtde", conn=s.number, msg=name)
                return wire.frame(kind, struct.pack(">B", 1))
            if kind == wire.DATA_PACKAGE:
                recipe_id = payload[0]
                if not 1 <= recipe_id <= len(s.inputs):
                    c.record(port="rtde", conn=s.number, msg=name, recipe=recipe_id,
                             error="unknown recipe")
                    return None
                names, types = s.inputs[recipe_id - 1]
                values = wire.unpack_values(types, payload[1:])
                c.write_inputs(names, values)
                cmd = values[0] if names and names[0].startswith("input_int_register_") else None
                if cmd:
                    c.commands_received += 1
                c.record(port="rtde", conn=s.number, msg=name, recipe=recipe_id,
                         values=dict(zip(names, values)))
                return None
            c.record(port="rtde", conn=s.number, msg=name, error="unexpected message")
            return None

    # dashboard
    def _serve_dashboard(self, sock: socket.socket) -> None:
        number = self._next_number("dashboard")
        with self.controller.lock:
            self._peers.append(sock)
            self.controller.record(port="dashboard", conn=number, event="connect")
        self._spawn(self._dashboard_reader, f"dashboard-{number}", sock, number)

    def _dashboard_reader(self, sock: socket.socket, number: int) -> None:
        c = self.controller
        try:
            sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
            buf = b""
            while True:
                data = sock.recv(4096)
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.decode("utf-8", "replace").strip("\r")
                    with c.lock:
                        c.received["dashboard"] += len(raw) + 1
                        if c.lost is not None:
                            continue
                        reply = c.dashboard(line)
                        c.record(port="dashboard", conn=number, command=line, reply=reply)
                    sock.sendall(reply.encode() + b"\n")
                    if reply == "Disconnected":
                        raise ConnectionAbortedError
        except OSError:
            pass
        self._forget_peer(sock)

    def _forget_peer(self, sock: socket.socket) -> None:
        with self.controller.lock:
            if sock in self._peers:
                self._peers.remove(sock)
        _close_socket(sock)

    # script port
    def _serve_script(self, sock: socket.socket) -> None:
        number = self._next_number("script")
        with self.controller.lock:
            self._peers.append(sock)
            self.controller.record(port="script", conn=number, event="connect")
        self._spawn(self._script_reader, f"script-{number}", sock, number)

    def _script_reader(self, sock: socket.socket, number: int) -> None:
        c = self.controller
        try:
            for text in _read_programs(sock, lambda: self._closing.is_set()):
                with c.lock:
                    c.received["script"] += len(text.encode())
                    if c.lost is not None:
                        continue
                    if not c.remote_control:
                        c.record(port="script", conn=number, event="ignored",
                                 reason="local control", bytes=len(text.encode()))
                        continue
                    c.start_script(text, "script port")
        except OSError:
            pass
        self._forget_peer(sock)

    # the External Control URCap
    def _urcap_request(self) -> None:
        """Play reached an External Control node: fetch the script from the PC and run it."""
        c = self.controller
        o = self.options
        deadline = time.monotonic() + o.urcap_connect_timeout_s
        sock = None
        while not self._closing.is_set() and time.monotonic() < deadline:
            try:
                sock = socket.create_connection((o.urcap_host, o.urcap_port), timeout=1.0)
                break
            except OSError:
                time.sleep(0.05)
        if sock is None:
            with c.lock:
                c.popup(f"External Control: could not connect to {o.urcap_host}:{o.urcap_port}")
                c.stop_program("external control failed")
            return
        try:
            sock.sendall(b"request_program\n")
            programs = _read_programs(sock, lambda: self._closing.is_set(), idle_s=0.3,
                                      wrapped=False)
            text = next(iter(programs), None)
        except OSError:
            text = None
        finally:
            sock.close()
        with c.lock:
            if text is None:
                c.popup("External Control: no program received")
                c.stop_program("external control failed")
                return
            c.start_script("def external_control():\n" + text + "end\n", "external control")

    # control channel
    def _serve_control(self, sock: socket.socket) -> None:
        self._spawn(self._control_reader, "control", sock)

    def _control_reader(self, sock: socket.socket) -> None:
        f = sock.makefile("rwb")
        try:
            for raw in f:
                try:
                    request = json.loads(raw)
                    reply = {"ok": True, **self._control(request)}
                except Exception as err:  # noqa: BLE001 (every bad request is reported back)
                    reply = {"ok": False, "error": f"{type(err).__name__}: {err}"}
                f.write(json.dumps(reply).encode() + b"\n")
                f.flush()
                if reply.get("shutdown"):
                    break
        except OSError:
            pass
        finally:
            f.close()
            sock.close()

    def _control(self, r: dict[str, Any]) -> dict[str, Any]:
        try:
            return self._control_locked(r)
        finally:
            self._sync_lost_state()   # a fault switch takes effect before the reply

    def _control_locked(self, r: dict[str, Any]) -> dict[str, Any]:
        c = self.controller
        cmd = r.get("cmd")
        with c.lock:
            if cmd == "status":
                return c.status()
            if cmd == "fault":
                c.set_fault(str(r["name"]), bool(r.get("on", True)), str(r.get("mode", "drop")))
                return {}
            if cmd == "reset":
                for name in ("protective_stop", "emergency_stop", "program_stopped"):
                    setattr(c.faults, name, False)
                c.lost = None
                c.remote_control = True
                c.popups.clear()
                return {}
            if cmd == "events":
                since = int(r.get("since", 0))
                return {"events": [e for e in c.events if e["seq"] > since],
                        "last": c.event_seq}
            if cmd == "pendant":
                action = r.get("action")
                if action == "load":
                    return {"reply": self._pendant_load(str(r["program"]))}
                if action == "play":
                    if r.get("program"):
                        self._pendant_load(str(r["program"]))
                    return {"reply": c.play()}
                if action == "stop":
                    c.stop_program("pendant stop")
                    return {"reply": "Stopped"}
                raise ValueError(f"unknown pendant action {action!r}")
            if cmd == "ping":
                return {"endpoints": self.endpoints}
            if cmd == "tcp_offset":
                # an operator changing the TCP on the pendant (metres, rotation vector)
                v = [float(x) for x in r["value"]]
                if len(v) != 6:
                    raise ValueError("tcp_offset needs six numbers")
                c.flange_T_tcp = geometry.pose_from_xyz_rotvec(np.asarray(v[:3]) * 1000.0, v[3:])
                return {}
            if cmd == "time_scale":
                scale = float(r["value"])
                if not scale > 0.0:
                    raise ValueError("time_scale must be positive")
                if c.motion is not None:
                    raise ValueError("cannot change the time scale during a motion")
                self.options = c.options = dataclasses.replace(c.options, time_scale=scale)
                return {}
        raise ValueError(f"unknown control command {cmd!r}")

    def _pendant_load(self, program: str) -> str:
        """Load on the teach pendant (allowed in local control)."""
        c = self.controller
        name = os.path.basename(program)
        if name not in self.options.programs:
            return f"File not found: {program}"
        c.stop_program("load")
        c.loaded_program = name
        return f"Loading program: /programs/{name}"


def _read_programs(sock: socket.socket, closing: Callable[[], bool], idle_s: float = 0.05,
                   wrapped: bool = True):
    """Yield each script program arriving on ``sock`` once nothing more arrived for ``idle_s``
    (a 42 kB upload comes in several segments). A ``wrapped`` program (the script port) is a
    ``def name():`` ... ``end`` block; an unwrapped one (what ur_rtde hands the URCap) is the
    bare body."""
    buf = b""
    sock.settimeout(idle_s)
    while not closing():
        try:
            data = sock.recv(65536)
        except TimeoutError:
            if not buf.strip():
                continue
            if wrapped and not buf.rstrip().endswith(b"end"):
                continue                      # an upload still on its way
            text = buf.decode("utf-8", "replace")
            buf = b""
            if wrapped and not PROGRAM_RE.search(text):
                continue
            yield text
            continue
        if not data:
            return
        buf += data



def start(world: Any, host: str, port: int | None = None,
          options: dict[str, Any] | None = None) -> UrEmulator:
    """The sim cell's start function: serve ``world`` as a UR controller on ``host``.

    :param port: ur_rtde's ports are fixed; ``None`` or 30004 only
    :param options: :class:`UrEmulatorOptions` fields
    """
    if port not in (None, RTDE_PORT):
        raise ConfigError("<ur emulator options>", "port",
                          f"the UR ports are fixed by ur_rtde (RTDE {RTDE_PORT}); choose the "
                          "emulator's address with --host 127.0.0.N instead")
    known = {f.name for f in dataclasses.fields(UrEmulatorOptions)}
    opts = {}
    for key, value in (options or {}).items():
        if key not in known:
            raise ConfigError("<ur emulator options>", key, "unknown option (accepted: "
                              f"{', '.join(sorted(known))})")
        opts[key] = tuple(value) if isinstance(value, list) else value
    try:
        settings = UrEmulatorOptions(**opts)
    except (TypeError, ValueError) as err:
        raise ConfigError("<ur emulator options>", "options", str(err)) from err
    return UrEmulator(world, host, settings).start()
