"""A fake ITRI RAS controller ("Ethernet Server, command communication mode") moving the robot
of a SimWorld, on loopback TCP (:func:`start`), on a pseudo-terminal (:func:`start_pty`, for the
driver's serial path) or behind an RFC 2217 terminal server (:func:`start_rfc2217`: pyserial's
``PortManager`` in front of the pty, for ``rfc2217://`` URLs).

Dialect: :class:`Dialect`, the command table of docs/itri7a6.md written from that document
(verbs, terminators, units, Euler convention) with the driver's key names, so a test can
change both ends with one mapping while neither side borrows the other's reading of the
table. Requests end with the terminator
(several ``\\n``-separated commands in one request are executed in order, as the ROS 1 client
sends them); each reply token ends with the reply terminator. A command is answered ``IRA``, a
query ``IRA`` and then its data in a second token. A query whose IP argument is not the
client's address gets no reply at all (what users of the real controller report), a refused
command gets ``ERR,<code>,<text>``:

1 unknown command · 2 bad arguments · 3 target out of reach or beyond a joint limit ·
5 busy (a motion is running) · 6 not in command mode (program stopped) · 7 protective stop ·
8 emergency stop.

Motions play in wall time scaled by ``time_scale``; the run status is 0 idle, 1 moving,
2 protective stop, 3 emergency stop, 4 program stopped (the dialect's first values). ``MOVJ``
moves to the forward kinematics of the joint target along a straight line (the world plans
linear moves only; the driver never sends ``MOVJ``). Fault switches: ``world.faults``
(protective_stop, emergency_stop, program_stopped; drop_feedback: queries get no reply) and
:class:`EmulatorFaults` (unresponsive), plus ``drop_connections()``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import socket
import string
import threading
import time
import tty
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import serial
import serial.rfc2217

from wocfd import geometry
from wocfd.errors import RobotFaultError, UnreachableError
from wocfd.safety import MotionSpeed
from wocfd.typed import dataclass_from_mapping

from . import kinematics

log = logging.getLogger(__name__)

ERR_UNKNOWN, ERR_ARGUMENTS, ERR_UNREACHABLE = 1, 2, 3
ERR_BUSY, ERR_NOT_READY, ERR_PROTECTIVE_STOP, ERR_EMERGENCY_STOP = 5, 6, 7, 8

#: Longest request accepted (bytes before the terminator).
MAX_REQUEST_BYTES = 4096


@dataclass(frozen=True)
class Dialect:
    """The RAS command table as the controller reads it (docs/itri7a6.md, "The dialect"): the
    first word of each template is the verb dispatched on, its placeholders name the
    arguments in the order they arrive; reply numbers use ``number_format``, poses ``euler``
    and ``angle_unit``; the run status reported is the first value of each ``run_status_*``."""

    terminator: str = "\0"
    reply_terminator: str = "\0"
    ack_token: str = "IRA"
    error_prefix: str = "ERR"
    commands_acked: bool = True
    get_pose: str = "NETS_GETPOS {ip}"
    get_joints: str = "NETS_GETDEG {ip}"
    get_run_status: str = "NETS_GETRUNSTATUS {ip}"
    move_linear: str = "MOVL {x} {y} {z} {rx} {ry} {rz}"
    move_joint: str = "MOVJ {j1} {j2} {j3} {j4} {j5} {j6}"
    set_line_speed: str = "SETLINESPEED {mm_s}"
    set_ptp_speed: str = "SETPTPSPEED {percent}"
    stop: str = "STOP"
    number_format: str = "{:.3f}"
    angle_unit: Literal["deg", "rad"] = "deg"
    euler: str = "xyz"
    run_status_idle: tuple[int, ...] = (0,)
    run_status_moving: tuple[int, ...] = (1,)
    run_status_protective_stop: tuple[int, ...] = (2,)
    run_status_emergency_stop: tuple[int, ...] = (3,)
    run_status_program_stopped: tuple[int, ...] = (4,)

    def __post_init__(self):
        if not self.terminator or not self.reply_terminator:
            raise ValueError("terminator and reply_terminator must not be empty")
        if len({self.verb(n) for n in QUERIES}) != len(QUERIES):
            raise ValueError("get_pose, get_joints and get_run_status need distinct verbs")
        for name in ("run_status_idle", "run_status_moving", "run_status_protective_stop",
                     "run_status_emergency_stop", "run_status_program_stopped"):
            if not getattr(self, name):
                raise ValueError(f"{name} needs at least one value")
        geometry.euler_to_matrix(self.euler, (0.0, 0.0, 0.0))    # raises if unknown

    def verb(self, name: str) -> str:
        return getattr(self, name).split()[0].upper()

    def arguments(self, name: str) -> list[str]:
        """The placeholders of a template in the order they stand."""
        return [f for _, f, _, _ in string.Formatter().parse(getattr(self, name)) if f]

    def pose_values(self, base_T_flange: np.ndarray) -> list[float]:
        """x, y, z (mm), then the Euler angles in ``euler`` order and ``angle_unit``."""
        angles = geometry.matrix_to_euler(self.euler, np.asarray(base_T_flange)[:3, :3])
        return [float(v) for v in np.asarray(base_T_flange)[:3, 3]] + self.angles_out(angles)

    def pose_from_values(self, xyz, angles) -> np.ndarray:
        return geometry.make_transform(
            geometry.euler_to_matrix(self.euler, self.angles_in(angles)),
            np.asarray(xyz, dtype=float))

    def angles_out(self, radians) -> list[float]:
        return [math.degrees(a) if self.angle_unit == "deg" else float(a) for a in radians]

    def angles_in(self, angles) -> list[float]:
        return [math.radians(a) if self.angle_unit == "deg" else float(a) for a in angles]


#: the templates that are queries (they carry the client's IP and are answered with data)
QUERIES = ("get_pose", "get_joints", "get_run_status")


@dataclass(frozen=True)
class EmulatorSettings:
    """:param time_scale: simulated seconds per wall second when playing a motion
    :param scan_period_s: wall time between motion updates
    :param rotation_speed_deg_s: how fast MOVL rotates (RAS sets no rotation speed)
    :param client_ip: the IP queries must carry; empty: the TCP peer's address (pty: 127.0.0.1)
    """

    time_scale: float = 1.0
    scan_period_s: float = 0.005
    rotation_speed_deg_s: float = 45.0
    client_ip: str = ""

    def __post_init__(self):
        for name in ("time_scale", "scan_period_s", "rotation_speed_deg_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive")


@dataclass
class EmulatorFaults:
    """Switches a test flips from its own thread."""

    unresponsive: bool = False   # read requests, answer nothing (a cable pulled)
    #: verbs the controller executes but whose replies are lost (TCP path)
    silent_verbs: frozenset = frozenset()


class _Refusal(Exception):
    """A command the controller refuses; ``token`` is the error reply."""

    def __init__(self, token: str):
        super().__init__(token)
        self.token = token


class RasController:
    """The controller logic, independent of the transport: ``handle`` one request line."""

    def __init__(self, world, dialect: Dialect, settings: EmulatorSettings):
        self.world, self.dialect, self.settings = world, dialect, settings
        self.line_speed_mm_s = 100.0
        self.ptp_speed_percent = 10.0
        self._motion = None          # (Motion, wall start)
        self.history: deque[str] = deque(maxlen=1000)   # request lines, oldest first
        self.commands = 0                                # request lines that are not queries
        self._arm = kinematics.arm_for(world.scene.robot.model)
        self._lock = threading.Lock()
        d = dialect
        self._verbs = {d.verb("get_pose"): self._get_pose, d.verb("get_joints"): self._get_joints,
                       d.verb("get_run_status"): self._get_run_status,
                       d.verb("move_linear"): self._move_linear,
                       d.verb("move_joint"): self._move_joint,
                       d.verb("set_line_speed"): self._set_line_speed,
                       d.verb("set_ptp_speed"): self._set_ptp_speed, d.verb("stop"): self._stop}
        self._queries = {d.verb("get_pose"), d.verb("get_joints"), d.verb("get_run_status")}

    @property
    def moving(self) -> bool:
        """A motion is playing."""
        return self._motion is not None

    def _flag(self, name: str) -> bool:
        return bool(getattr(getattr(self.world, "faults", None), name, False))

    def handle(self, request: str, client_ip: str) -> list[str] | None:
        """Reply tokens for one request (several ``\\n``-separated commands allowed); ``None``
        means stay silent."""
        replies: list[str] = []
        for line in (part.strip() for part in request.split("\n")):
            if not line:
                continue
            self.history.append(line)
            words = line.split()
            verb, args = words[0].upper(), words[1:]
            if verb not in self._queries:
                self.commands += 1
            action = self._verbs.get(verb)
            if action is None:
                return replies + [f"{self.dialect.error_prefix},{ERR_UNKNOWN},unknown command "
                                  f"{verb}"]
            if verb in self._queries:
                if self._flag("drop_feedback"):
                    return None
                expected = self.settings.client_ip or client_ip
                if len(args) != 1 or args[0] != expected:
                    log.warning("RAS emulator: %r carries IP %r, not %r: no reply", line,
                                args[0] if args else "", expected)
                    return None
            with self._lock:
                try:
                    data = action(args)
                except _Refusal as refusal:
                    return replies + [refusal.token]
            if self.dialect.ack_token and (data or self.dialect.commands_acked):
                replies.append(self.dialect.ack_token)
            replies.extend(data)
        return replies

    # motion state
    def tick(self, now: float) -> None:
        """Advance the running motion; halt it on a fault."""
        with self._lock:
            if self._motion is None:
                return
            motion, start = self._motion
            if self._fault_error() is not None:
                self._halt(now)
            elif (now - start) * self.settings.time_scale >= motion.duration_s + motion.settle_s:
                self.world.arrive(motion)
                self._motion = None

    def _halt(self, now: float) -> None:
        if self._motion is not None:
            motion, start = self._motion
            self.world.halt(motion, min((now - start) * self.settings.time_scale,
                                        motion.duration_s))
            self._motion = None

    def _pose_now(self) -> np.ndarray:
        if self._motion is None:
            return self.world.reported_pose()
        motion, start = self._motion
        return motion.pose_at(min((time.monotonic() - start) * self.settings.time_scale,
                                  motion.duration_s))

    def _fault_error(self) -> int | None:
        if self._flag("emergency_stop"):
            return ERR_EMERGENCY_STOP
        if self._flag("protective_stop"):
            return ERR_PROTECTIVE_STOP
        if self._flag("program_stopped"):
            return ERR_NOT_READY
        return None

    def run_status(self) -> int:
        d = self.dialect
        if self._flag("emergency_stop"):
            return d.run_status_emergency_stop[0]
        if self._flag("protective_stop"):
            return d.run_status_protective_stop[0]
        if self._flag("program_stopped"):
            return d.run_status_program_stopped[0]
        return d.run_status_moving[0] if self._motion is not None else d.run_status_idle[0]

    # verbs; each returns the data tokens after the ack or raises a refusal
    def _refuse(self, code: int, text: str):
        raise _Refusal(f"{self.dialect.error_prefix},{code},{text}")

    def _numbers(self, args: list[str], count: int) -> list[float]:
        try:
            values = [float(a) for a in " ".join(args).replace(",", " ").split()]
        except ValueError:
            values = []
        if len(values) != count or not np.all(np.isfinite(values)):
            self._refuse(ERR_ARGUMENTS, f"expected {count} numbers")
        return values

    def _format(self, values) -> str:
        return ",".join(self.dialect.number_format.format(float(v)) for v in values)

    def _get_pose(self, args) -> list[str]:
        return [self._format(self.dialect.pose_values(self._pose_now()))]

    def _get_joints(self, args) -> list[str]:
        return [self._format(self.dialect.angles_out(self._joints_now()))]

    def _joints_now(self) -> np.ndarray:
        if self._arm is None:
            self._refuse(ERR_UNKNOWN, "this simulated robot has no joints")
        if self._motion is None:
            return self.world.joint_positions()
        motion, start = self._motion
        t = min((time.monotonic() - start) * self.settings.time_scale, motion.duration_s)
        return motion.joints_at(t, self._arm)

    def _get_run_status(self, args) -> list[str]:
        return [str(self.run_status())]

    def _check_can_move(self) -> None:
        fault = self._fault_error()
        if fault is not None:
            self._refuse(fault, {ERR_EMERGENCY_STOP: "emergency stop",
                                 ERR_PROTECTIVE_STOP: "protective stop",
                                 ERR_NOT_READY: "not in command mode"}[fault])
        if self._motion is not None:
            self._refuse(ERR_BUSY, "motion running")

    def _start(self, plan) -> None:
        try:
            motion = plan()
        except UnreachableError as err:
            self._refuse(ERR_UNREACHABLE, str(err).replace(",", ";"))
        except RobotFaultError as err:   # a fault switched on since _check_can_move looked
            self._refuse(self._fault_error() or ERR_NOT_READY, str(err).replace(",", ";"))
        self._motion = (motion, time.monotonic())

    def _named(self, template: str, args: list[str]) -> dict[str, float]:
        """The numbers of a command by the placeholder names of its template."""
        names = self.dialect.arguments(template)
        return dict(zip(names, self._numbers(args, len(names))))

    def _move_linear(self, args) -> list[str]:
        v = self._named("move_linear", args)
        self._check_can_move()
        target = self.dialect.pose_from_values([v["x"], v["y"], v["z"]],
                                               [v["rx"], v["ry"], v["rz"]])
        speed = MotionSpeed(self.line_speed_mm_s, np.radians(self.settings.rotation_speed_deg_s))
        self._start(lambda: self.world.plan_move(target, speed))
        return []

    def _move_joint(self, args) -> list[str]:
        v = self._named("move_joint", args)
        joints = np.array(self.dialect.angles_in([v[f"j{i}"] for i in range(1, 7)]))
        if self._arm is None:
            self._refuse(ERR_UNKNOWN, "this simulated robot has no joints")
        violations = self._arm.limit_violations(joints)
        if violations:
            self._refuse(ERR_UNREACHABLE, "; ".join(violations))
        self._check_can_move()
        # The world plans straight lines only: go there linearly, at the PTP share of the
        # scene's speeds.
        share = self.ptp_speed_percent / 100.0
        rob = self.world.scene.robot
        speed = MotionSpeed(rob.speed_mm_s * share, rob.speed_rad_s * share)
        target = self._arm.forward(joints)
        self._start(lambda: self.world.plan_move(target, speed))
        return []

    def _set_line_speed(self, args) -> list[str]:
        (value,) = self._numbers(args, 1)
        if not value > 0.0:
            self._refuse(ERR_ARGUMENTS, "line speed must be positive")
        self.line_speed_mm_s = value
        return []

    def _set_ptp_speed(self, args) -> list[str]:
        (value,) = self._numbers(args, 1)
        if not 0.0 < value <= 100.0:
            self._refuse(ERR_ARGUMENTS, "PTP speed must be 0..100 %")
        self.ptp_speed_percent = value
        return []

    def _stop(self, args) -> list[str]:
        self._halt(time.monotonic())
        return []


class _LoopThread:
    """An asyncio loop in a daemon thread that runs ``main`` until ``close()``."""

    def __init__(self, name: str):
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._closed = False

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main_wrapper())
        finally:
            self._loop.close()

    async def _main_wrapper(self) -> None:
        self._stop = asyncio.Event()
        try:
            await self._setup()
        except BaseException as err:  # noqa: BLE001 (report any start failure to the starting thread)
            self._error = err
            self._started.set()
            return
        self._started.set()
        try:
            while not self._stop.is_set():
                try:
                    self.controller.tick(time.monotonic())
                except Exception:  # a bug in a tick must not silently kill the controller
                    log.exception("RAS emulator: tick failed")
                try:
                    await asyncio.wait_for(self._stop.wait(), self.settings.scan_period_s)
                except asyncio.TimeoutError:
                    pass
        finally:
            await self._teardown()

    def _start_thread(self, timeout_s: float = 5.0) -> None:
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError(f"RAS emulator did not start within {timeout_s} s")
        if self._error is not None:
            self._thread.join(timeout_s)
            raise self._error

    def close(self) -> None:
        """Stop serving, drop every connection, join the thread (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ItriEmulator(_LoopThread):
    """The RAS emulator on loopback TCP; use :func:`start`."""

    def __init__(self, world, host: str, port: int, dialect: Dialect,
                 settings: EmulatorSettings):
        super().__init__(f"itri-emulator:{port}")
        self.world, self.host, self.port = world, host, port
        self.dialect, self.settings = dialect, settings
        self.faults = EmulatorFaults()
        self.controller = RasController(world, dialect, settings)
        self.requests = 0
        self._writers: set[asyncio.StreamWriter] = set()
        self._sessions: set[asyncio.Task] = set()

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def describe(self) -> str:
        return f"ITRI RAS controller emulator on {self.url} (NUL-terminated commands)"

    def drop_connections(self) -> None:
        """Close every client connection; the listener stays."""
        def drop():
            for writer in list(self._writers):
                writer.close()
        self._loop.call_soon_threadsafe(drop)

    async def _setup(self) -> None:
        self._server = await asyncio.start_server(self._serve, self.host, self.port,
                                                  limit=MAX_REQUEST_BYTES)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _teardown(self) -> None:
        self._server.close()
        for task in list(self._sessions):
            task.cancel()
        await asyncio.gather(*self._sessions, return_exceptions=True)
        await self._server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")[0]
        term = self.dialect.terminator.encode("ascii")
        self._writers.add(writer)
        self._sessions.add(asyncio.current_task())
        try:
            while not self._stop.is_set():
                try:
                    raw = await reader.readuntil(term)
                except asyncio.LimitOverrunError:
                    log.warning("RAS emulator: request longer than %d bytes; closing",
                                MAX_REQUEST_BYTES)
                    return
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                await self._answer(raw[:-len(term)], peer, writer)
        finally:
            self._writers.discard(writer)
            self._sessions.discard(asyncio.current_task())
            writer.close()

    async def _answer(self, raw: bytes, peer: str, writer: asyncio.StreamWriter) -> None:
        self.requests += 1
        while self.faults.unresponsive:
            if self._stop.is_set():
                return
            await asyncio.sleep(self.settings.scan_period_s)
        text = raw.decode("ascii", errors="replace")
        replies = self.controller.handle(text, peer)
        if text.split()[:1] and text.split()[0].upper() in self.faults.silent_verbs:
            replies = None   # executed, but its acknowledgement never arrives
        end = self.dialect.reply_terminator.encode("ascii")
        try:
            for token in replies or []:
                writer.write(token.encode("ascii", errors="replace") + end)
                await writer.drain()   # one write per token, as a controller sending them apart
        except ConnectionError:
            pass   # the client gave up on this request (a late answer after a fault)


class ItriPtyEmulator(_LoopThread):
    """The RAS emulator on a pseudo-terminal: the driver opens ``device`` as a serial port."""

    def __init__(self, world, dialect: Dialect, settings: EmulatorSettings):
        super().__init__("itri-emulator:pty")
        self.world, self.dialect, self.settings = world, dialect, settings
        self.faults = EmulatorFaults()
        self.controller = RasController(world, dialect, settings)
        self.requests = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.device = os.ttyname(self._slave)
        self._inbox = b""

    @property
    def url(self) -> str:
        return self.device

    def describe(self) -> str:
        return f"ITRI RAS controller emulator on pseudo-terminal {self.device}"

    async def _setup(self) -> None:
        self._loop.add_reader(self._master, self._readable)

    async def _teardown(self) -> None:
        self._loop.remove_reader(self._master)
        os.close(self._master)
        os.close(self._slave)

    def _readable(self) -> None:
        try:
            self._inbox += os.read(self._master, 4096)
        except OSError:
            return
        term = self.dialect.terminator.encode("ascii")
        while term in self._inbox:
            raw, self._inbox = self._inbox.split(term, 1)
            self.requests += 1
            if self.faults.unresponsive:
                continue
            ip = self.settings.client_ip or "127.0.0.1"
            replies = self.controller.handle(raw.decode("ascii", errors="replace"), ip)
            end = self.dialect.reply_terminator.encode("ascii")
            for token in replies or []:
                os.write(self._master, token.encode("ascii", errors="replace") + end)
        if len(self._inbox) > MAX_REQUEST_BYTES:
            self._inbox = b""


class _LinelessPort:
    """The terminal server's view of its serial port: data and settings go to the pty, the modem
    lines are fixed (a pty has none, and PortManager asks for them)."""

    cts = dsr = cd = True
    ri = False

    def __init__(self, port: serial.Serial):
        object.__setattr__(self, "_port", port)

    def __getattr__(self, name):
        return getattr(self._port, name)

    def __setattr__(self, name, value):
        if name in ("rts", "dtr", "break_condition"):
            object.__setattr__(self, name, value)
        else:
            setattr(self._port, name, value)


class _SocketWriter:
    """The thread-safe ``write`` PortManager sends Telnet negotiation through."""

    def __init__(self, sock: socket.socket):
        self._sock, self._lock = sock, threading.Lock()

    def write(self, data: bytes) -> None:
        with self._lock:
            self._sock.sendall(data)


class ItriRfc2217Emulator:
    """The pty emulator behind an RFC 2217 terminal server on loopback; one client at a time.
    Use :func:`start_rfc2217`; the driver opens ``url``."""

    def __init__(self, world, host: str, port: int, options: Mapping[str, Any] | None):
        self.pty = start_pty(world, options)
        self.controller, self.faults = self.pty.controller, self.pty.faults
        self._listener = socket.create_server((host, port))
        self.host, self.port = host, self._listener.getsockname()[1]
        self._closed = threading.Event()
        self._threads: list[threading.Thread] = []
        self._clients: list[socket.socket] = []
        self._spawn(self._accept_loop, "accept")

    @property
    def url(self) -> str:
        return f"rfc2217://{self.host}:{self.port}"

    def describe(self) -> str:
        return f"ITRI RAS controller emulator behind an RFC 2217 terminal server at {self.url}"

    def _spawn(self, target, name: str, *args) -> None:
        t = threading.Thread(target=target, args=args, name=f"rfc2217-{name}", daemon=True)
        self._threads.append(t)
        t.start()

    def _accept_loop(self) -> None:
        self._listener.settimeout(0.1)
        while not self._closed.is_set():
            try:
                client, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            self._clients.append(client)
            self._bridge(client)   # one client at a time, as a terminal-server port

    def _bridge(self, client: socket.socket) -> None:
        line = serial.Serial(self.pty.device, 115200, timeout=0.05)
        manager = serial.rfc2217.PortManager(_LinelessPort(line), _SocketWriter(client))
        done = threading.Event()

        def to_client():
            while not (done.is_set() or self._closed.is_set()):
                try:
                    data = line.read(line.in_waiting or 1)
                    if data:
                        client.sendall(b"".join(manager.escape(data)))
                except (OSError, serial.SerialException):
                    return

        up = threading.Thread(target=to_client, name="rfc2217-up", daemon=True)
        up.start()
        client.settimeout(0.1)
        try:
            while not self._closed.is_set():
                try:
                    data = client.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    break
                line.write(b"".join(manager.filter(data)))
        except (OSError, serial.SerialException):
            pass
        finally:
            done.set()
            up.join(2.0)   # it reads the line: close that only after it stopped
            client.close()
            line.close()

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._listener.close()
        for client in self._clients:
            try:
                client.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in self._threads:
            t.join(2.0)
        self.pty.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _split_options(options: Mapping[str, Any] | None) -> tuple[Dialect, EmulatorSettings]:
    options = dict(options or {})
    dialect = dataclass_from_mapping(Dialect, options.pop("dialect", None),
                                     file="<itri7a6 emulator options>", key="itri7a6.dialect")
    settings = dataclass_from_mapping(EmulatorSettings, options,
                                      file="<itri7a6 emulator options>", key="itri7a6")
    return dialect, settings


def start(world, host: str = "127.0.0.1", port: int = 0,
          options: Mapping[str, Any] | None = None) -> ItriEmulator:
    """Start a RAS emulator for ``world`` on TCP in a background thread.

    :param port: 0 picks a free port; read it back from the handle's ``port``
    :param options: ``EmulatorSettings`` keys and ``dialect`` (:class:`Dialect` overrides)
    """
    dialect, settings = _split_options(options)
    emulator = ItriEmulator(world, host, port, dialect, settings)
    emulator._start_thread()
    return emulator


def start_pty(world, options: Mapping[str, Any] | None = None) -> ItriPtyEmulator:
    """Start a RAS emulator for ``world`` on a pseudo-terminal (``handle.device``)."""
    dialect, settings = _split_options(options)
    emulator = ItriPtyEmulator(world, dialect, settings)
    emulator._start_thread()
    return emulator



def start_rfc2217(world, host: str = "127.0.0.1", port: int = 0,
                  options: Mapping[str, Any] | None = None) -> ItriRfc2217Emulator:
    """Start the pty emulator behind an RFC 2217 terminal server (``handle.url`` is
    ``rfc2217://host:port``); options as for :func:`start_pty`."""
    return ItriRfc2217Emulator(world, host, port, options)
