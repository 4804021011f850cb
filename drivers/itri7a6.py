"""ITRI 7A6 robot driver: the ITRI controller software RAS, driven in its ASCII command dialect
("Ethernet Server, command communication mode") over any pyserial URL.

Every request is one ASCII command followed by a terminator (NUL by default); the controller
answers with an ``IRA`` token and, for queries, a data token, each NUL-terminated. Queries carry
the client PC's own IP address. No public document specifies the dialect and the public clients
disagree (which query returns joints and which the Cartesian pose, the Euler convention, whether
the NUL is sent), so all of it is a command table in the config (:class:`RasDialect`);
``docs/itri7a6.md`` lists the defaults, their sources and what to check on a real controller.

The transport is ``serial.serial_for_url``: ``socket://host:port`` for TCP/IP, ``/dev/ttyUSB0``
for RS-232, ``rfc2217://host:port`` behind a terminal server. The driver sets conservative
speeds (``SETPTPSPEED``, ``SETLINESPEED``) on every new connection before any motion, never
sends ``MOVJ`` (a joint move is not a straight line and the safety gate checks straight lines),
and waits for the end of a ``MOVL`` by polling ``NETS_GETRUNSTATUS`` with its own deadline.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import string
import threading
import time
import urllib.parse
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import serial

from wocfd import geometry
from wocfd.clock import Clock
from wocfd.errors import (ConfigError, ConnectionLostError, DriverOperationError,
                          DriverTimeoutError, ProtocolError, RobotFaultError, UnreachableError)
from wocfd.plugins import Robot, RobotFault, RobotState
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.typed import dataclass_from_mapping, require_positive

log = logging.getLogger(__name__)

#: Placeholders each template may use.
TEMPLATE_FIELDS = {
    "get_pose": {"ip"}, "get_joints": {"ip"}, "get_run_status": {"ip"},
    "move_linear": {"x", "y", "z", "rx", "ry", "rz"},
    "move_joint": {"j1", "j2", "j3", "j4", "j5", "j6"},
    "set_line_speed": {"mm_s"}, "set_ptp_speed": {"percent"}, "stop": set(),
}

_NUMBER_SPLIT = re.compile(r"[,\s]+")

#: Longest reply token accepted; anything longer is garbage, not a RAS reply.
MAX_TOKEN_BYTES = 1024


@dataclass(frozen=True)
class RasDialect:
    """The RAS command table. Templates are Python format strings; numbers are formatted with
    ``number_format``. Defaults and their sources: docs/itri7a6.md."""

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
    unreachable_error_codes: tuple[int, ...] = (3,)
    fault_error_codes: tuple[int, ...] = (7, 8)

    def __post_init__(self):
        if not self.terminator or not self.reply_terminator:
            raise ValueError("terminator and reply_terminator must not be empty")
        for text in (self.terminator, self.reply_terminator, self.ack_token, self.error_prefix):
            if not text.isascii():
                raise ValueError(f"{text!r} is not ASCII")
        for name, allowed in TEMPLATE_FIELDS.items():
            template = getattr(self, name)
            used = {f for _, f, _, _ in string.Formatter().parse(template) if f}
            if used - allowed:
                raise ValueError(f"{name}: unknown placeholder(s) {sorted(used - allowed)} in "
                                 f"{template!r} (allowed: {sorted(allowed) or 'none'})")
            if not template.strip() or not template.isascii():
                raise ValueError(f"{name}: template must be non-empty ASCII")
        queries = [self.verb(n) for n in ("get_pose", "get_joints", "get_run_status")]
        if len(set(queries)) != 3:
            raise ValueError(f"get_pose, get_joints and get_run_status need distinct verbs, "
                             f"got {queries}")
        try:
            self.number_format.format(1.5)
        except (ValueError, IndexError, KeyError) as err:
            raise ValueError(f"number_format {self.number_format!r}: {err}") from None
        if self.angle_unit not in ("deg", "rad"):
            raise ValueError("angle_unit must be deg or rad")
        try:
            geometry.matrix_to_euler(self.euler, np.eye(3))
        except ValueError as err:
            raise ValueError(f"euler: {err}") from None

    def verb(self, name: str) -> str:
        """The first word of a template (what a controller dispatches on)."""
        return getattr(self, name).split()[0].upper()

    def render(self, name: str, **values: Any) -> str:
        numbers = {k: (self.number_format.format(v) if isinstance(v, float) else v)
                   for k, v in values.items()}
        return getattr(self, name).format(**numbers)

    # poses
    def pose_to_values(self, base_T_flange: np.ndarray) -> list[float]:
        """x, y, z (mm) and rx, ry, rz in ``euler`` order and ``angle_unit``."""
        angles = geometry.matrix_to_euler(self.euler, np.asarray(base_T_flange)[:3, :3])
        if self.angle_unit == "deg":
            angles = np.degrees(angles)
        return [float(v) for v in base_T_flange[:3, 3]] + [float(a) for a in angles]

    def values_to_pose(self, values) -> np.ndarray:
        angles = np.asarray(values[3:6], dtype=float)
        if self.angle_unit == "deg":
            angles = np.radians(angles)
        return geometry.make_transform(geometry.euler_to_matrix(self.euler, angles),
                                       np.asarray(values[:3], dtype=float))

    def angles_out(self, radians) -> list[float]:
        return [math.degrees(a) if self.angle_unit == "deg" else float(a) for a in radians]

    def angles_in(self, angles) -> list[float]:
        return [math.radians(a) if self.angle_unit == "deg" else float(a) for a in angles]


def dialect_from_mapping(mapping: dict | None) -> RasDialect:
    """The dialect with the config's overrides; errors name the ``dialect.<key>``."""
    try:
        return dataclass_from_mapping(RasDialect, mapping or {}, file="", key="dialect")
    except ConfigError as err:
        raise ValueError(f"{err.key}: {err.reason}") from None


def parse_numbers(text: str, count: int, what: str) -> list[float]:
    """``count`` numbers separated by commas and/or whitespace.

    :raises ProtocolError: a different count or something that is not a finite number
    """
    parts = [p for p in _NUMBER_SPLIT.split(text.strip()) if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ProtocolError(f"{what}: reply {text!r} does not hold {count} numbers")
    return values


# --- transport -----------------------------------------------------------------------------

class RasLink:
    """Lock-step, terminator-framed ASCII requests over a pyserial URL.

    :param url: anything ``serial.serial_for_url`` opens (``socket://``, a device, ``rfc2217://``)
    :param timeout_s: how long one reply token may take
    """

    #: Longest single blocking read; the token deadline is checked between reads.
    READ_QUANTUM_S = 0.05

    def __init__(self, url: str, dialect: RasDialect, *, timeout_s: float,
                 baudrate: int = 115200):
        self.url, self.dialect = url, dialect
        self.timeout_s = timeout_s
        self.baudrate = baudrate
        self._port: serial.SerialBase | None = None
        self._buffer = b""

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        try:
            port = serial.serial_for_url(self.url, baudrate=self.baudrate, do_not_open=True,
                                         timeout=min(self.timeout_s, self.READ_QUANTUM_S))
            if not self.url.startswith("rfc2217://"):   # pyserial's rfc2217 refuses one
                port.write_timeout = self.timeout_s
            port.open()
        except (serial.SerialException, ValueError, OSError) as err:
            raise ConnectionLostError(f"cannot open {self.url}: {err}") from err
        self._port = port
        self._buffer = b""

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def request(self, text: str, *, replies: int) -> list[str]:
        """Send ``text`` and read ``replies`` tokens after the acknowledgement token.

        :raises ProtocolError: the controller answered with an error token or no ack
        :raises DriverTimeoutError: a token did not arrive within ``timeout_s``
        :raises ConnectionLostError: the transport failed (the link is closed then)
        """
        d = self.dialect
        if self._port is None:
            raise ConnectionLostError(f"{self.url}: not connected")
        try:
            self._port.reset_input_buffer()   # stale tokens of an earlier, timed-out request
            self._buffer = b""
            self._port.write(text.encode("ascii") + d.terminator.encode("ascii"))
            if replies == 0 and not d.commands_acked:
                return []
            tokens: list[str] = []
            acked = not d.ack_token
            while len(tokens) < replies or not acked:
                token = self._read_token(text)
                if d.error_prefix and token.upper().startswith(d.error_prefix.upper()):
                    raise ControllerRefusal(text, token, d)
                if not acked:
                    if not token.startswith(d.ack_token):
                        raise ProtocolError(f"{self.url}: {text!r}: expected {d.ack_token!r}, "
                                            f"got {token!r}")
                    acked = True
                    token = token[len(d.ack_token):].strip(" ,")
                    if not token:
                        continue   # data, if any, follows in its own token
                tokens.append(token)
            return tokens
        except DriverOperationError:
            raise   # ours (timeouts are OSErrors too): not a transport failure
        except serial.SerialTimeoutException as err:
            self.close()
            raise DriverTimeoutError(f"{self.url}: {text!r}: write timed out") from err
        except (serial.SerialException, OSError) as err:
            self.close()
            raise ConnectionLostError(f"{self.url}: {text!r}: connection lost ({err})") from err

    def _read_token(self, request: str) -> str:
        end = self.dialect.reply_terminator.encode("ascii")
        deadline = time.monotonic() + self.timeout_s
        while end not in self._buffer:
            if time.monotonic() > deadline:
                hint = (" (is the controller reachable, and client_ip this PC's address? RAS "
                        "ignores queries that carry another IP)" if self._is_query(request)
                        else "")
                raise DriverTimeoutError(f"{self.url}: no reply to {request!r} within "
                                         f"{self.timeout_s:.2f} s{hint}")
            chunk = self._port.read(1)
            waiting = self._port.in_waiting if chunk else 0
            if waiting:
                chunk += self._port.read(waiting)
            self._buffer += chunk
            if len(self._buffer) > MAX_TOKEN_BYTES:
                raise ProtocolError(f"{self.url}: reply to {request!r} exceeds "
                                    f"{MAX_TOKEN_BYTES} bytes without a terminator")
        token, self._buffer = self._buffer.split(end, 1)
        try:
            return token.decode("ascii").strip()
        except UnicodeDecodeError:
            raise ProtocolError(f"{self.url}: reply to {request!r} is not ASCII: "
                                f"{token[:40]!r}") from None

    def _is_query(self, request: str) -> bool:
        d = self.dialect
        return request.split()[0].upper() in {d.verb("get_pose"), d.verb("get_joints"),
                                              d.verb("get_run_status")}


class ControllerRefusal(ProtocolError):
    """The controller answered with an error token ``ERR,<code>,<text>``."""

    def __init__(self, request: str, token: str, dialect: RasDialect):
        rest = token[len(dialect.error_prefix):].strip(" ,:")
        parts = [p.strip() for p in re.split(r"[,\s]+", rest, maxsplit=1)] if rest else []
        try:
            self.error_code: int | None = int(parts[0])
            self.text = parts[1] if len(parts) > 1 else ""
        except (ValueError, IndexError):
            self.error_code, self.text = None, rest
        super().__init__(f"controller refused {request!r}: {token!r}")


# --- the driver ----------------------------------------------------------------------------

class Itri7a6Robot(Robot):
    """An ITRI 7A6 (or other RAS-controlled arm) over the RAS command dialect.

    :param url: pyserial URL of the controller: ``socket://192.168.1.10:4000``, ``/dev/ttyUSB0``,
        ``rfc2217://terminal-server:7001``
    :param client_ip: this PC's IP as the controller knows it (queries carry it); ``auto`` takes
        the local address of the route to a ``socket://`` host
    :param baudrate: serial line speed (ignored by ``socket://``)
    :param timeout_s: how long one reply may take
    :param poll_interval_s: pause between run-status queries while a move runs
    :param line_speed_mm_s: the fastest linear speed the driver ever commands; also the speed
        set on connect
    :param ptp_speed_percent: the joint-move speed set on connect (the driver sends no joint moves;
        this protects against a program or pendant that does)
    :param start_timeout_s: how long after ``MOVL`` the robot may take to report motion
    :param move_timeout_factor: a move may take this many times its nominal duration ...
    :param move_timeout_margin_s: ... plus this much before the driver stops it and fails
    :param auto_reconnect: reopen the link on the next request after it failed
    :param dialect: overrides of the command table (:class:`RasDialect` keys)
    """

    sim_cell_kind = "itri7a6"   # the `wocfd sim-cell` kind that emulates this controller

    def __init__(self, *, url: str, client_ip: str = "auto", baudrate: int = 115200,
                 timeout_s: float = 1.0, poll_interval_s: float = 0.02,
                 line_speed_mm_s: float = 50.0, ptp_speed_percent: float = 5.0,
                 start_timeout_s: float = 1.0, move_timeout_factor: float = 2.0,
                 move_timeout_margin_s: float = 5.0, auto_reconnect: bool = True,
                 dialect: dict | None = None,
                 clock: Clock | None = None, limits: SafetyLimits | None = None,
                 settle_s: float = 0.0):
        super().__init__(clock=clock, limits=limits, settle_s=settle_s)
        require_positive(timeout_s=timeout_s, poll_interval_s=poll_interval_s,
                         line_speed_mm_s=line_speed_mm_s, start_timeout_s=start_timeout_s,
                         move_timeout_factor=move_timeout_factor)
        if not 0.0 < ptp_speed_percent <= 100.0:
            raise ValueError("ptp_speed_percent must be in (0, 100]")
        if move_timeout_margin_s < 0.0:
            raise ValueError("move_timeout_margin_s must not be negative")
        self.dialect = dialect_from_mapping(dialect)
        if client_ip == "auto" and not url.startswith("socket://"):
            raise ValueError("client_ip: 'auto' works only with socket:// URLs; give this PC's IP")
        self.url = url
        self.client_ip = client_ip
        self.timeout_s = timeout_s
        self.poll_interval_s = poll_interval_s
        self.line_speed_mm_s = line_speed_mm_s
        self.ptp_speed_percent = ptp_speed_percent
        self.start_timeout_s = start_timeout_s
        self.move_timeout_factor = move_timeout_factor
        self.move_timeout_margin_s = move_timeout_margin_s
        self.auto_reconnect = auto_reconnect
        self._link = RasLink(url, self.dialect, timeout_s=timeout_s, baudrate=baudrate)
        self._io_lock = threading.RLock()
        self._ip = client_ip
        self._line_speed_set: float | None = None   # None: speeds not yet set on this link
        self._lost = False

    @property
    def where(self) -> str:
        return f"ITRI RAS controller {self.url}"

    # lifecycle hooks
    def _connect(self) -> None:
        self._ip = resolve_client_ip(self.url) if self.client_ip == "auto" else self.client_ip
        self._open_link()
        try:
            self._set_speeds(self.line_speed_mm_s)
            self._query_run_status()
        except Exception:
            self._link.close()
            raise

    def _close(self) -> None:
        with self._io_lock:
            self._link.close()
            self._line_speed_set = None

    def _open_link(self) -> None:
        try:
            self._link.open()
        except ConnectionLostError as err:
            raise ConnectionLostError(f"cannot connect to {self.where}: {err}") from err
        self._line_speed_set = None
        self._lost = False

    # requests
    def _request(self, template: str, *, replies: int, **values: Any) -> list[str]:
        text = self.dialect.render(template, **values)
        with self._io_lock:
            if not self._link.is_open:
                if self._lost and not self.auto_reconnect:
                    raise ConnectionLostError(f"{self.where}: connection lost (auto_reconnect "
                                              "is off; close and connect again)")
                self._open_link()
                log.info("%s: reconnected", self.where)
            try:
                return self._link.request(text, replies=replies)
            except ConnectionLostError:
                self._lost = True
                self._line_speed_set = None
                raise
            except DriverTimeoutError:
                # Drop the link: a late reply would otherwise be read as the next answer.
                self._link.close()
                self._lost = True
                self._line_speed_set = None
                raise

    def _command(self, template: str, **values: Any) -> None:
        self._request(template, replies=0, **values)

    def _query(self, template: str) -> str:
        return self._request(template, replies=1, ip=self._ip)[0]

    def _query_run_status(self) -> int:
        token = self._query("get_run_status")
        try:
            return int(float(token))
        except ValueError:
            raise ProtocolError(f"{self.where}: run status reply {token!r} is not a number") \
                from None

    def _query_pose(self) -> np.ndarray:
        values = parse_numbers(self._query("get_pose"), 6, f"{self.where}: pose query")
        return self.dialect.values_to_pose(values)

    def joint_positions(self) -> np.ndarray:
        """Joint angles (radians) from the joint query; diagnostics only."""
        self._require_connected()
        values = parse_numbers(self._query("get_joints"), 6, f"{self.where}: joint query")
        return np.array(self.dialect.angles_in(values))

    # state
    def _read_state(self) -> RobotState:
        with self._io_lock:
            stamp = self.clock.now()
            status = self._query_run_status()
            pose = self._query_pose()
        fault, detail = self._fault_of(status)
        return RobotState(base_T_flange=pose, stamp=stamp,
                          moving=status in self.dialect.run_status_moving,
                          fault=fault, detail=detail)

    def _fault_of(self, status: int) -> tuple[RobotFault | None, str]:
        d = self.dialect
        if status in d.run_status_emergency_stop:
            return RobotFault.EMERGENCY_STOP, f"run status {status}"
        if status in d.run_status_protective_stop:
            return RobotFault.PROTECTIVE_STOP, f"run status {status}"
        if status in d.run_status_program_stopped:
            return RobotFault.PROGRAM_STOPPED, f"run status {status}"
        if status not in d.run_status_idle and status not in d.run_status_moving:
            return RobotFault.CONTROLLER_ERROR, f"unknown run status {status}"
        return None, ""

    # motion
    def _set_speeds(self, line_speed_mm_s: float) -> None:
        """SETPTPSPEED and SETLINESPEED on a fresh link; SETLINESPEED again when it changes."""
        with self._io_lock:
            if self._line_speed_set is None:
                self._command("set_ptp_speed", percent=float(self.ptp_speed_percent))
            if self._line_speed_set != line_speed_mm_s:
                self._command("set_line_speed", mm_s=float(line_speed_mm_s))
                self._line_speed_set = line_speed_mm_s

    def _move_linear(self, base_T_flange: np.ndarray, speed: MotionSpeed) -> None:
        line_speed = min(speed.linear_mm_s, self.line_speed_mm_s)
        values = self.dialect.pose_to_values(base_T_flange)
        with self._io_lock:
            self._set_speeds(line_speed)   # on a new link: both speeds, before anything moves
            status = self._query_run_status()     # fresh, just before the command
            fault, detail = self._fault_of(status)
            if fault is not None:
                raise RobotFaultError(f"{self.where}: not moving: {fault.value} ({detail})")
            if status in self.dialect.run_status_moving:
                raise DriverOperationError(f"{self.where}: controller reports a motion running")
            start = self._query_pose()
            try:
                self._command("move_linear", **dict(zip(("x", "y", "z", "rx", "ry", "rz"),
                                                        values)))
            except ControllerRefusal as err:
                if err.error_code in self.dialect.unreachable_error_codes:
                    raise UnreachableError(f"{self.where}: {err}") from err
                if err.error_code in self.dialect.fault_error_codes:
                    raise RobotFaultError(f"{self.where}: {err}") from err
                raise
            except (DriverTimeoutError, ConnectionLostError):
                # The MOVL may have reached the controller and its acknowledgement not us:
                # the robot may be moving. Stop it (on a fresh link) before failing.
                self._try_stop()
                raise
        dist_mm, dist_rad = geometry.pose_distance(start, base_T_flange)
        nominal_s = max(dist_mm / line_speed, dist_rad / speed.angular_rad_s)
        try:
            self._await_motion(base_T_flange, self.start_timeout_s + nominal_s *
                               self.move_timeout_factor + self.move_timeout_margin_s)
        except (DriverTimeoutError, ConnectionLostError):
            self._try_stop()   # in doubt whether it still moves: stop it
            raise

    def _await_motion(self, target: np.ndarray, budget_s: float) -> None:
        """Poll the run status until the robot has moved and stopped, or stands at the target."""
        now = time.monotonic()
        start_deadline, deadline = now + self.start_timeout_s, now + budget_s
        seen_moving = False
        while True:
            status = self._query_run_status()
            fault, detail = self._fault_of(status)
            if fault is not None:
                raise RobotFaultError(f"{self.where}: move failed: {fault.value} ({detail})")
            if status in self.dialect.run_status_moving:
                seen_moving = True
            elif seen_moving:
                return
            else:
                dist_mm, dist_rad = geometry.pose_distance(self._query_pose(), target)
                if dist_mm <= self.reach_tolerance_mm and dist_rad <= self.reach_tolerance_rad:
                    return   # a move too short to be seen moving
                if time.monotonic() > start_deadline:
                    raise DriverOperationError(
                        f"{self.where}: MOVL was accepted but the robot did not start within "
                        f"{self.start_timeout_s:.2f} s and stands {dist_mm:.2f} mm from the target")
            if time.monotonic() > deadline:
                self._try_stop()
                raise DriverTimeoutError(f"{self.where}: move not finished within "
                                         f"{budget_s:.2f} s; stopped")
            time.sleep(self.poll_interval_s)

    def _stop(self) -> None:
        # Best effort, like every driver: a stop that cannot reach the controller is logged
        # (the move that was running has failed with its own error already).
        try:
            self._command("stop")
        except DriverOperationError as err:
            log.warning("%s: stop: %s", self.where, err)

    def _try_stop(self) -> None:
        self._stop()


def resolve_client_ip(url: str) -> str:
    """The local IP address this PC uses to reach the host of a ``socket://`` URL (no packet is
    sent: connecting a UDP socket only picks the route)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "socket" or not parts.hostname:
        raise ValueError(f"cannot find the client IP for {url!r}; set client_ip")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect((parts.hostname, parts.port or 9))
        except OSError as err:
            raise ConnectionLostError(f"no route to {parts.hostname}: {err}") from err
        return probe.getsockname()[0]

