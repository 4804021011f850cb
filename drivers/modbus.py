"""Modbus/TCP robot driver: wocfd is the Modbus client of a robot controller or PLC that moves
the robot when told.

The handshake (register map in ``docs/modbus.md``): wocfd writes a command block (command code,
target pose, speed) and then, in a separate write, a new sequence number; the controller acts on
the change of that number, answers with ``ACK_SEQ`` and, when the command has finished (done,
refused or interrupted), ``DONE_SEQ`` plus an error code. A heartbeat register that the
controller keeps changing proves that its program is alive; no command is sent on a silent
heartbeat or on a status that was not read just now.

Everything about the map is data (:class:`ModbusMap`): addresses, float32 word/byte order or
scaled int16, the pose's rotation convention. The controller emulator
(``wocfd.sim.modbus_emulator``) has its own map, written from the same document.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from wocfd import geometry
from wocfd.clock import Clock
from wocfd.errors import (ConnectionLostError, DriverOperationError, DriverTimeoutError,
                          ProtocolError, RobotFaultError, UnreachableError)
from wocfd.plugins import Robot, RobotFault, RobotState
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.typed import require_positive

log = logging.getLogger(__name__)

#: Most registers one read may ask for (Modbus application protocol, FC3/FC4).
MAX_READ_REGISTERS = 125


class Command(enum.IntEnum):
    """Values of the ``CMD_CODE`` register."""

    NONE = 0
    MOVE_LINEAR = 1
    STOP = 2
    RESET = 3


class StatusBit(enum.IntFlag):
    """Bits of the ``STATUS`` register."""

    READY = 1 << 0            # program running, remote commands accepted
    BUSY = 1 << 1             # a motion is in progress
    DONE = 1 << 2             # the command DONE_SEQ names finished without error
    ERROR = 1 << 3            # the command DONE_SEQ names failed; ERROR_CODE says why
    PROTECTIVE_STOP = 1 << 4
    EMERGENCY_STOP = 1 << 5


class ControllerError(enum.IntEnum):
    """Values of the ``ERROR_CODE`` register."""

    NONE = 0
    UNKNOWN_COMMAND = 1
    INVALID_ARGUMENT = 2
    UNREACHABLE = 3
    NOT_READY = 4
    PROTECTIVE_STOP = 5
    EMERGENCY_STOP = 6
    STOPPED = 7
    INTERNAL = 8


_CONTROLLER_ERROR_TEXT = {
    ControllerError.UNKNOWN_COMMAND: "unknown command code",
    ControllerError.INVALID_ARGUMENT: "invalid target or speed",
    ControllerError.UNREACHABLE: "target out of reach or beyond a joint limit",
    ControllerError.NOT_READY: "controller not ready or busy",
    ControllerError.PROTECTIVE_STOP: "protective stop",
    ControllerError.EMERGENCY_STOP: "emergency stop",
    ControllerError.STOPPED: "motion stopped before the target",
    ControllerError.INTERNAL: "controller internal error",
}


def controller_error_text(code: int) -> str:
    try:
        return _CONTROLLER_ERROR_TEXT[ControllerError(code)]
    except (ValueError, KeyError):
        return f"controller error code {code}"


def next_sequence(seq: int) -> int:
    """The sequence number after ``seq``: 1..65535, never 0 (0 means "no command yet")."""
    return seq % 0xFFFF + 1


# --- register map and encoding -------------------------------------------------------------

#: Offsets of the fields inside the command and status blocks, in values (a value is one
#: register for int16, two for float32); see docs/modbus.md.
COMMAND_FIELDS = ("cmd_code", "target", "speed", "cmd_seq")
STATUS_FIELDS = ("status_bits", "ack_seq", "done_seq", "error_code", "heartbeat", "pose")


@dataclass(frozen=True)
class ModbusMap:
    """Where the registers are and how numbers are encoded. Addresses are 0-based PDU
    addresses (PLC "40001" is 0). A field address left ``None`` follows from its block's start
    address and the encoding (docs/modbus.md has both layouts)."""

    encoding: Literal["float32", "int16"] = "float32"
    word_order: Literal["big", "little"] = "big"
    byte_order: Literal["big", "little"] = "big"
    linear_scale_mm: float = 0.1
    angular_scale: float = 0.01
    angle_unit: Literal["deg", "rad"] = "deg"
    rotation: str = "xyz"
    status_table: Literal["holding", "input"] = "holding"
    command_address: int = 0
    status_address: int = 100
    cmd_code_address: int | None = None
    target_address: int | None = None
    speed_address: int | None = None
    cmd_seq_address: int | None = None
    status_bits_address: int | None = None
    ack_seq_address: int | None = None
    done_seq_address: int | None = None
    error_code_address: int | None = None
    heartbeat_address: int | None = None
    heartbeat_mask: int = 0xFFFF
    pose_address: int | None = None

    def __post_init__(self):
        if self.encoding not in ("float32", "int16"):
            raise ValueError(f"encoding must be float32 or int16, not {self.encoding!r}")
        for name in ("word_order", "byte_order"):
            if getattr(self, name) not in ("big", "little"):
                raise ValueError(f"{name} must be big or little")
        if self.angle_unit not in ("deg", "rad"):
            raise ValueError("angle_unit must be deg or rad")
        if self.status_table not in ("holding", "input"):
            raise ValueError("status_table must be holding or input")
        require_positive(linear_scale_mm=self.linear_scale_mm, angular_scale=self.angular_scale)
        if not 1 <= self.heartbeat_mask <= 0xFFFF:
            raise ValueError("heartbeat_mask must be 1..65535")
        if self.rotation != "rotvec":
            try:
                geometry.euler_to_matrix(self.rotation, (0.0, 0.0, 0.0))
                geometry.matrix_to_euler(self.rotation, np.eye(3))
            except ValueError as err:
                raise ValueError(f"rotation must be 'rotvec' or a Tait-Bryan Euler sequence "
                                 f"such as 'xyz' or 'ZYX': {err}") from None
        self._check_block("command", COMMAND_FIELDS)
        self._check_block("status", STATUS_FIELDS)
        if self.status_table == "holding":
            self._check_block("command and status", COMMAND_FIELDS + STATUS_FIELDS)

    # layout
    @property
    def width(self) -> int:
        """Registers per encoded number."""
        return 2 if self.encoding == "float32" else 1

    def address(self, field: str) -> int:
        explicit = getattr(self, f"{field}_address")
        if explicit is not None:
            return explicit
        w = self.width
        offsets = {"cmd_code": 0, "target": 1, "speed": 1 + 6 * w, "cmd_seq": 1 + 8 * w,
                   "status_bits": 0, "ack_seq": 1, "done_seq": 2, "error_code": 3,
                   "heartbeat": 4, "pose": 5}
        base = self.command_address if field in COMMAND_FIELDS else self.status_address
        return base + offsets[field]

    def count(self, field: str) -> int:
        """Registers the field occupies."""
        return {"target": 6, "pose": 6, "speed": 2}.get(field, 0) * self.width or 1

    def span(self, field: str) -> range:
        start = self.address(field)
        return range(start, start + self.count(field))

    def _check_block(self, what: str, names: tuple[str, ...]) -> None:
        if self.heartbeat_mask != 0xFFFF and \
                self.address("heartbeat") == self.address("status_bits"):
            names = tuple(n for n in names if n != "heartbeat")   # a heartbeat bit in STATUS
        spans = sorted(((self.span(n), n) for n in names), key=lambda sn: sn[0].start)
        for (a, na), (b, nb) in zip(spans, spans[1:]):
            if b.start < a.stop:
                raise ValueError(f"{what} registers overlap: {na} {a.start}..{a.stop - 1} and "
                                 f"{nb} {b.start}..{b.stop - 1}")
        for span, name in spans:
            if span.start < 0 or span.stop > 0x10000:
                raise ValueError(f"{name} address {span.start} is outside 0..65535")

    # numbers
    def encode(self, values, kinds: str) -> list[int]:
        """Registers for ``values``; ``kinds`` has one letter per value, ``l`` (mm, mm/s) or
        ``a`` (angle unit, angle unit/s), which picks the int16 scale.

        :raises ValueError: a value is not finite or does not fit a scaled int16
        """
        values = [float(v) for v in values]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"cannot encode non-finite values {values}")
        if self.encoding == "int16":
            regs = []
            for v, k in zip(values, kinds, strict=True):
                scale = self.linear_scale_mm if k == "l" else self.angular_scale
                n = round(v / scale)
                if not -0x8000 <= n <= 0x7FFF:
                    unit = "mm" if k == "l" else self.angle_unit
                    raise ValueError(f"{v:.3f} {unit} does not fit a scaled int16 "
                                     f"(±{0x7FFF * scale:.2f} {unit} at {scale:g} {unit}/count)")
                regs.append(n & 0xFFFF)
            return regs
        regs = ModbusTcpClient.convert_to_registers(values, ModbusTcpClient.DATATYPE.FLOAT32,
                                                    word_order=self.word_order)
        return [_swap_bytes(r) for r in regs] if self.byte_order == "little" else regs

    def decode(self, registers, kinds: str) -> list[float]:
        """Inverse of :meth:`encode`."""
        regs = [int(r) for r in registers]
        if len(regs) != len(kinds) * self.width:
            raise ValueError(f"{len(regs)} registers do not hold {len(kinds)} {self.encoding}")
        if self.encoding == "int16":
            return [(r - 0x10000 if r & 0x8000 else r) *
                    (self.linear_scale_mm if k == "l" else self.angular_scale)
                    for r, k in zip(regs, kinds)]
        if self.byte_order == "little":
            regs = [_swap_bytes(r) for r in regs]
        values = ModbusTcpClient.convert_from_registers(regs, ModbusTcpClient.DATATYPE.FLOAT32,
                                                        word_order=self.word_order)
        return [float(v) for v in (values if isinstance(values, list) else [values])]

    def _angles_out(self, radians) -> list[float]:
        return [math.degrees(a) if self.angle_unit == "deg" else float(a) for a in radians]

    def _angles_in(self, angles) -> np.ndarray:
        return np.array([math.radians(a) if self.angle_unit == "deg" else a for a in angles])

    def pose_to_values(self, base_T_flange: np.ndarray) -> list[float]:
        """x, y, z (mm) and the three rotation numbers in the configured convention and unit."""
        r = np.asarray(base_T_flange, dtype=float)[:3, :3]
        rot = (geometry.matrix_to_rotvec(r) if self.rotation == "rotvec"
               else geometry.matrix_to_euler(self.rotation, r))
        return [float(v) for v in base_T_flange[:3, 3]] + self._angles_out(rot)

    def values_to_pose(self, values) -> np.ndarray:
        xyz, rot = np.asarray(values[:3], dtype=float), self._angles_in(values[3:6])
        r = (geometry.rotvec_to_matrix(rot) if self.rotation == "rotvec"
             else geometry.euler_to_matrix(self.rotation, rot))
        return geometry.make_transform(r, xyz)

    def pose_registers(self, base_T_flange: np.ndarray) -> list[int]:
        return self.encode(self.pose_to_values(base_T_flange), "lllaaa")

    def pose_from_registers(self, registers) -> np.ndarray:
        values = self.decode(registers, "lllaaa")
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"pose registers hold non-finite values {values}")
        return self.values_to_pose(values)

    def speed_registers(self, speed: MotionSpeed) -> list[int]:
        return self.encode([speed.linear_mm_s, self._angles_out([speed.angular_rad_s])[0]], "la")

    def speed_from_registers(self, registers) -> tuple[float, float]:
        """(linear mm/s, angular rad/s); not checked, the controller decides what it accepts."""
        lin, ang = self.decode(registers, "la")
        return lin, float(self._angles_in([ang])[0])


def _swap_bytes(register: int) -> int:
    return ((register & 0xFF) << 8) | (register >> 8)


# --- heartbeat -----------------------------------------------------------------------------

class Heartbeat(enum.Enum):
    ALIVE = "alive"
    DEAD = "dead"
    UNKNOWN = "unknown"


class HeartbeatMonitor:
    """Judges the controller's heartbeat register from timed samples.

    Alive: the value changed within ``timeout_s``. Dead: it stayed the same for longer than
    ``timeout_s`` while being watched. A gap between samples longer than ``timeout_s`` loses
    track (a toggling bit may have flipped twice), and the verdict is unknown until it changes
    again or ``timeout_s`` passes under watch.
    """

    def __init__(self, timeout_s: float):
        self.timeout_s = float(timeout_s)
        self.reset()

    def reset(self) -> None:
        self._value: int | None = None
        self._last_sample: float | None = None
        self._last_change: float | None = None
        self._watch_start = 0.0

    def observe(self, value: int, t: float) -> None:
        if self._last_sample is None or t - self._last_sample > self.timeout_s:
            self._last_change = None
            self._watch_start = t
        elif value != self._value:
            self._last_change = t
        self._value = value
        self._last_sample = t

    def verdict(self, t: float) -> Heartbeat:
        if self._last_sample is None:
            return Heartbeat.UNKNOWN
        if self._last_change is not None and t - self._last_change <= self.timeout_s:
            return Heartbeat.ALIVE
        since = self._last_change if self._last_change is not None else self._watch_start
        return Heartbeat.DEAD if t - since > self.timeout_s else Heartbeat.UNKNOWN


# --- the driver ----------------------------------------------------------------------------

@dataclass(frozen=True)
class ControllerStatus:
    """One decoded read of the status block."""

    stamp: float
    bits: StatusBit
    ack_seq: int
    done_seq: int
    error_code: int
    heartbeat: int
    base_T_flange: np.ndarray


class ModbusRobot(Robot):
    """A robot behind a Modbus/TCP server (robot controller or PLC); see docs/modbus.md.

    :param host: controller address
    :param port: Modbus/TCP port
    :param device_id: Modbus unit id
    :param timeout_s: connect and reply timeout of each request
    :param poll_interval_s: pause between status reads while waiting for a command
    :param ack_timeout_s: how long the controller may take to acknowledge a command
    :param heartbeat_timeout_s: the heartbeat register must change at least this often
    :param move_timeout_factor: a move may take this many times its nominal duration ...
    :param move_timeout_margin_s: ... plus this much, before the driver stops it and fails
    :param auto_reconnect: reconnect on the next request after the connection was lost
    The remaining options are the :class:`ModbusMap` fields (encoding, word order, addresses).
    """

    sim_cell_kind = "modbus"   # the `wocfd sim-cell` kind that emulates this controller

    def __init__(self, *, host: str, port: int = 502, device_id: int = 1,
                 timeout_s: float = 0.5, poll_interval_s: float = 0.01,
                 ack_timeout_s: float = 1.0, heartbeat_timeout_s: float = 1.0,
                 move_timeout_factor: float = 2.0, move_timeout_margin_s: float = 5.0,
                 auto_reconnect: bool = True,
                 encoding: Literal["float32", "int16"] = "float32",
                 word_order: Literal["big", "little"] = "big",
                 byte_order: Literal["big", "little"] = "big",
                 linear_scale_mm: float = 0.1, angular_scale: float = 0.01,
                 angle_unit: Literal["deg", "rad"] = "deg", rotation: str = "xyz",
                 status_table: Literal["holding", "input"] = "holding",
                 command_address: int = 0, status_address: int = 100,
                 cmd_code_address: int | None = None, target_address: int | None = None,
                 speed_address: int | None = None, cmd_seq_address: int | None = None,
                 status_bits_address: int | None = None, ack_seq_address: int | None = None,
                 done_seq_address: int | None = None, error_code_address: int | None = None,
                 heartbeat_address: int | None = None, heartbeat_mask: int = 0xFFFF,
                 pose_address: int | None = None,
                 wocfd_heartbeat_address: int | None = None,
                 clock: Clock | None = None, limits: SafetyLimits | None = None,
                 settle_s: float = 0.0):
        super().__init__(clock=clock, limits=limits, settle_s=settle_s)
        require_positive(timeout_s=timeout_s, poll_interval_s=poll_interval_s,
                         ack_timeout_s=ack_timeout_s, heartbeat_timeout_s=heartbeat_timeout_s,
                         move_timeout_factor=move_timeout_factor)
        if move_timeout_margin_s < 0.0:
            raise ValueError("move_timeout_margin_s must not be negative")
        if not 0 <= port <= 65535 or not 0 <= device_id <= 255:
            raise ValueError("port must be 0..65535 and device_id 0..255")
        local = locals()   # the map options are spelled out above so the signature is the schema
        self.map = ModbusMap(**{f.name: local[f.name] for f in fields(ModbusMap)})
        self.host, self.port, self.device_id = host, port, device_id
        self.timeout_s = timeout_s
        self.poll_interval_s = poll_interval_s
        self.ack_timeout_s = ack_timeout_s
        self.move_timeout_factor = move_timeout_factor
        self.move_timeout_margin_s = move_timeout_margin_s
        self.auto_reconnect = auto_reconnect
        self.heartbeat = HeartbeatMonitor(heartbeat_timeout_s)
        if wocfd_heartbeat_address is not None:
            if not 0 <= wocfd_heartbeat_address <= 0xFFFF:
                raise ValueError("wocfd_heartbeat_address must be 0..65535")
            taken = [n for n in ("cmd_code", "target", "speed", "cmd_seq", *STATUS_FIELDS)
                     if wocfd_heartbeat_address in self.map.span(n)]
            if taken:
                raise ValueError(f"wocfd_heartbeat_address {wocfd_heartbeat_address} overlaps "
                                 f"{taken[0]}")
        #: a register wocfd counts up while it is alive (docs/modbus.md, "When wocfd goes away")
        self.wocfd_heartbeat_address = wocfd_heartbeat_address
        self._beat, self._beat_sent = 0, 0.0
        self._reads = _plan_reads(self.map)
        self._client: ModbusTcpClient | None = None
        self._io_lock = threading.RLock()   # one transaction (or command sequence) at a time
        self._seq = 0                       # the last CMD_SEQ wocfd wrote (or found)
        self._seq_known = False             # False after connect/reconnect: read CMD_SEQ first
        self._lost = False

    @property
    def where(self) -> str:
        return f"Modbus controller {self.host}:{self.port} (unit {self.device_id})"

    # lifecycle hooks
    def _connect(self) -> None:
        self._client = ModbusTcpClient(self.host, port=self.port, timeout=self.timeout_s,
                                       retries=0)
        if not self._client.connect():
            self._client = None
            raise ConnectionLostError(f"cannot connect to {self.where}: refused or unreachable "
                                      f"within {self.timeout_s:.2f} s")
        self._lost = False
        try:
            self._sync_sequence()
            self._read_status()   # proves the status registers exist as mapped
        except Exception:
            self._drop_client()
            raise

    def _close(self) -> None:
        self._drop_client()

    def _drop_client(self) -> None:
        with self._io_lock:
            if self._client is not None:
                self._client.close()
                self._client = None
            self._seq_known = False
            self.heartbeat.reset()

    # state
    def _read_state(self) -> RobotState:
        st = self._read_status()
        verdict = self.heartbeat.verdict(time.monotonic())
        deadline = time.monotonic() + self.heartbeat.timeout_s + self.poll_interval_s
        while verdict is Heartbeat.UNKNOWN and time.monotonic() < deadline:
            time.sleep(self.poll_interval_s)
            st = self._read_status()
            verdict = self.heartbeat.verdict(time.monotonic())
        fault, detail = self._fault_of(st, verdict)
        if fault is None and st.bits & StatusBit.ERROR:
            detail = f"last command failed: {controller_error_text(st.error_code)}"
        return RobotState(base_T_flange=st.base_T_flange, stamp=st.stamp,
                          moving=bool(st.bits & StatusBit.BUSY), fault=fault, detail=detail)

    def _fault_of(self, st: ControllerStatus, verdict: Heartbeat) -> tuple[RobotFault | None, str]:
        if verdict is not Heartbeat.ALIVE:
            return (RobotFault.CONTROLLER_ERROR,
                    f"heartbeat register {self.map.address('heartbeat')} did not change for "
                    f"{self.heartbeat.timeout_s:.2f} s: the controller program is not running")
        if st.bits & StatusBit.EMERGENCY_STOP:
            return RobotFault.EMERGENCY_STOP, ""
        if st.bits & StatusBit.PROTECTIVE_STOP:
            return RobotFault.PROTECTIVE_STOP, ""
        if not st.bits & StatusBit.READY:
            return RobotFault.PROGRAM_STOPPED, "controller not ready (READY bit clear)"
        return None, ""

    def _read_status(self) -> ControllerStatus:
        """Read the status block; ``stamp`` is the clock time the first request went out."""
        regs: dict[int, int] = {}
        with self._io_lock:   # a stop() from another thread reads too; one sample at a time
            self._send_beat()
            stamp, wall = self.clock.now(), time.monotonic()
            for start, count in self._reads:
                values = self._read_registers(self.map.status_table, start, count)
                regs.update(zip(range(start, start + count), values))
            hb = regs[self.map.address("heartbeat")] & self.map.heartbeat_mask
            self.heartbeat.observe(hb, wall)   # the heartbeat runs in wall time, whatever the clock

        def field(name):
            return [regs[a] for a in self.map.span(name)]

        try:
            pose = self.map.pose_from_registers(field("pose"))
        except ValueError as err:
            raise ProtocolError(f"{self.where}: actual pose registers "
                                f"{self.map.address('pose')}..: {err}") from err
        return ControllerStatus(stamp=stamp, bits=StatusBit(field("status_bits")[0] & 0x3F),
                                ack_seq=field("ack_seq")[0], done_seq=field("done_seq")[0],
                                error_code=field("error_code")[0], heartbeat=hb,
                                base_T_flange=pose)

    # motion
    def _send_beat(self) -> None:
        """Count wocfd's own heartbeat register up, at most every 0.1 s: with every status
        read (polls during a command, ``state()`` while idle)."""
        if self.wocfd_heartbeat_address is None or time.monotonic() - self._beat_sent < 0.1:
            return
        self._beat = self._beat % 0xFFFF + 1
        self._call(f"write wocfd heartbeat at {self.wocfd_heartbeat_address}", "write_register",
                   self.wocfd_heartbeat_address, self._beat)
        self._beat_sent = time.monotonic()

    def _move_linear(self, base_T_flange: np.ndarray, speed: MotionSpeed) -> None:
        try:
            payload = {"target": self.map.pose_registers(base_T_flange),
                       "speed": self.map.speed_registers(speed)}
        except ValueError as err:
            raise DriverOperationError(f"{self.where}: cannot encode the move: {err}") from err
        start = self._usable_status()
        dist_mm, dist_rad = geometry.pose_distance(start.base_T_flange, base_T_flange)
        nominal_s = max(dist_mm / speed.linear_mm_s, dist_rad / speed.angular_rad_s)
        seq = self._send_command(Command.MOVE_LINEAR, payload)
        budget = (self.ack_timeout_s + nominal_s * self.move_timeout_factor
                  + self.move_timeout_margin_s)
        try:
            self._await_done(seq, "move", budget, stop_on_timeout=True)
        except (ConnectionLostError, DriverTimeoutError) as err:
            if not getattr(err, "stop_sent", False):
                self._try_stop()   # in doubt whether the move runs or stays armed: STOP
            raise

    def _stop(self) -> None:
        # Best effort, like every driver: a stop that cannot reach the controller is logged
        # (the move that was running has failed with its own error already).
        try:
            seq = self._send_command(Command.STOP, {})
            self._await_done(seq, "stop", self.ack_timeout_s, stop_on_timeout=False)
        except DriverOperationError as err:
            log.warning("%s: stop: %s", self.where, err)

    def reset(self) -> None:
        """Send RESET: the controller clears its ERROR bit and, when the cause is gone, a
        protective stop. Not part of the Robot interface; for operators and tests."""
        self._require_connected()
        seq = self._send_command(Command.RESET, {})
        self._await_done(seq, "reset", self.ack_timeout_s, stop_on_timeout=False)

    def _usable_status(self) -> ControllerStatus:
        """A status read just now, with a live heartbeat and no fault: the last check before a
        command goes out."""
        st = self._read_status()
        fault, detail = self._fault_of(st, self.heartbeat.verdict(time.monotonic()))
        if fault is not None:
            raise RobotFaultError(f"{self.where}: not moving: {fault.value}"
                                  + (f" ({detail})" if detail else ""))
        if st.bits & StatusBit.BUSY:
            raise DriverOperationError(f"{self.where}: controller is busy with another motion")
        return st

    def _send_command(self, code: Command, payload: dict[str, list[int]]) -> int:
        """Write the command block, then the new sequence number (the trigger); returns it."""
        with self._io_lock:
            if not self._seq_known:
                self._sync_sequence()
            seq = next_sequence(self._seq)
            block = {"cmd_code": [int(code)], **payload}
            for start, values in _contiguous_runs(self.map, block):
                self._call(f"write command block at {start}", "write_registers", start, values)
            address = self.map.address("cmd_seq")
            self._call(f"write CMD_SEQ at {address}", "write_register", address, seq)
            self._seq = seq
            log.debug("%s: sent %s as seq %d", self.where, code.name, seq)
            return seq

    def _await_done(self, seq: int, what: str, budget_s: float, *, stop_on_timeout: bool) -> None:
        """Poll the status until the controller reports command ``seq`` finished."""
        now = time.monotonic()
        ack_deadline, deadline = now + self.ack_timeout_s, now + budget_s
        acked = False
        while True:
            st = self._read_status()
            superseded = self._seq != seq and self._seq in (st.ack_seq, st.done_seq)
            if st.done_seq == seq:
                self._raise_for_result(st, what, seq)
                return
            if superseded:
                raise DriverOperationError(f"{self.where}: {what} (seq {seq}) was interrupted "
                                           "by a later command")
            acked = acked or st.ack_seq == seq
            fault, detail = self._fault_of(st, self.heartbeat.verdict(time.monotonic()))
            if fault is not None:
                if stop_on_timeout and fault is RobotFault.CONTROLLER_ERROR:
                    self._try_stop()
                raise RobotFaultError(f"{self.where}: {what} (seq {seq}) failed: {fault.value}"
                                      + (f" ({detail})" if detail else ""))
            now = time.monotonic()
            if not acked and now > ack_deadline:
                if stop_on_timeout:   # disarm: a program that starts late must not run it
                    self._try_stop()
                raise _stopped(DriverTimeoutError(
                    f"{self.where}: {what} (seq {seq}) not acknowledged within "
                    f"{self.ack_timeout_s:.2f} s (ACK_SEQ is {st.ack_seq}); is the controller "
                    "program watching CMD_SEQ?" + ("; STOP sent" if stop_on_timeout else "")),
                    stop_on_timeout)
            if now > deadline:
                if stop_on_timeout:
                    self._try_stop()
                raise _stopped(DriverTimeoutError(f"{self.where}: {what} (seq {seq}) not done "
                                                  f"within {budget_s:.2f} s; motion stopped"),
                               stop_on_timeout)
            time.sleep(self.poll_interval_s)

    def _raise_for_result(self, st: ControllerStatus, what: str, seq: int) -> None:
        if not st.bits & StatusBit.ERROR and st.error_code == ControllerError.NONE:
            return
        text = f"{self.where}: {what} (seq {seq}) failed: {controller_error_text(st.error_code)}"
        code = st.error_code
        if code == ControllerError.UNREACHABLE:
            raise UnreachableError(text)
        if code in (ControllerError.PROTECTIVE_STOP, ControllerError.EMERGENCY_STOP):
            raise RobotFaultError(text)
        if code in (ControllerError.UNKNOWN_COMMAND, ControllerError.INVALID_ARGUMENT):
            raise ProtocolError(text)
        raise DriverOperationError(text)

    def _try_stop(self) -> None:
        """Send STOP without waiting for it (the caller is failing already)."""
        try:
            self._send_command(Command.STOP, {})
        except DriverOperationError as err:
            log.warning("%s: could not send STOP: %s", self.where, err)

    # transport
    def _sync_sequence(self) -> None:
        """Continue from the controller's CMD_SEQ, so the next command is a change."""
        (self._seq,) = self._read_registers("holding", self.map.address("cmd_seq"), 1)
        self._seq_known = True

    def _read_registers(self, table: str, start: int, count: int) -> list[int]:
        method = "read_input_registers" if table == "input" else "read_holding_registers"
        rr = self._call(f"read {table} registers {start}..{start + count - 1}", method, start,
                        count=count)
        return list(rr.registers)

    def _call(self, what: str, method: str, *args, **kwargs):
        """One Modbus transaction (``method`` of the pymodbus client); library failures become
        wocfd errors that say what failed."""
        with self._io_lock:
            if self._client is None:
                raise ConnectionLostError(f"{self.where}: not connected")
            if self._lost and not self.auto_reconnect:
                raise ConnectionLostError(f"{self.where}: connection lost (auto_reconnect is "
                                          "off; close and connect again)")
            try:
                rr = getattr(self._client, method)(*args, device_id=self.device_id, **kwargs)
            except (ConnectionException, OSError) as err:
                # pymodbus lets a socket error through now and then (a reset while it sends)
                self._connection_failed()
                raise ConnectionLostError(f"{self.where}: {what}: connection lost or refused "
                                          f"({err})") from err
            except ModbusIOException as err:
                # A late reply would be taken for the next request's: start a new connection.
                self._connection_failed()
                raise DriverTimeoutError(f"{self.where}: {what}: no reply within "
                                         f"{self.timeout_s:.2f} s") from err
            except ModbusException as err:
                self._connection_failed()
                raise ProtocolError(f"{self.where}: {what}: {err}") from err
            if rr.isError():
                raise ProtocolError(f"{self.where}: {what}: {_exception_text(rr)}")
            if self._lost:
                log.info("%s: reconnected", self.where)
                self._lost = False
            return rr

    def _connection_failed(self) -> None:
        if self._client is not None:
            self._client.close()   # the next request reconnects (pymodbus connects on demand)
        self._lost = True
        self._seq_known = False
        self.heartbeat.reset()


def _stopped(err: Exception, stop_sent: bool) -> Exception:
    """``err``, marked as already followed by a STOP (so the caller does not send another)."""
    err.stop_sent = stop_sent
    return err


def _exception_text(rr) -> str:
    code = getattr(rr, "exception_code", None)
    try:
        name = ExcCodes(code).name
    except ValueError:
        name = "unknown"
    hint = {ExcCodes.ILLEGAL_ADDRESS: ": the register map does not match the controller "
                                      "(check the *_address options)",
            ExcCodes.ILLEGAL_FUNCTION: ": the controller does not support this function "
                                       "(check status_table)",
            ExcCodes.GATEWAY_NO_RESPONSE: ": no device with this unit id (check device_id)"
            }.get(code, "")
    return f"controller answered Modbus exception {code} ({name}){hint}"


def _plan_reads(m: ModbusMap) -> list[tuple[int, int]]:
    """(start, count) reads covering every status field, each at most MAX_READ_REGISTERS long;
    adjacent fields share a read (a gap may be undefined registers on the controller)."""
    spans = sorted((m.span(n) for n in STATUS_FIELDS), key=lambda r: r.start)
    reads: list[list[int]] = []
    for span in spans:
        if reads and span.start <= reads[-1][1] and span.stop - reads[-1][0] <= MAX_READ_REGISTERS:
            reads[-1][1] = max(reads[-1][1], span.stop)
        else:
            reads.append([span.start, span.stop])
    return [(start, stop - start) for start, stop in reads]


def _contiguous_runs(m: ModbusMap, block: dict[str, list[int]]) -> list[tuple[int, list[int]]]:
    """The fields of ``block`` (name -> registers) merged into runs of adjacent addresses, so
    the default layout goes out in one FC16 write. Never writes a register that is not a field."""
    runs: list[tuple[int, list[int]]] = []
    for start, values in sorted((m.address(n), v) for n, v in block.items()):
        if runs and runs[-1][0] + len(runs[-1][1]) == start:
            runs[-1][1].extend(values)
        else:
            runs.append((start, list(values)))
    return runs
