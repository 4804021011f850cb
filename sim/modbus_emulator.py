"""A Modbus/TCP robot controller on pymodbus's TCP server, moving the robot of a SimWorld by
the register map of docs/modbus.md. The map (:class:`RegisterMap`, the command, status and
error codes) is written from that document, not taken from the driver, so a misreading of it
on either side shows as a failing test.

It behaves like a PLC program: every scan (a few ms, or at once after a write to CMD_SEQ) it
advances the heartbeat, acts on a changed CMD_SEQ, plays the current motion in wall time scaled
by ``time_scale`` and publishes status and actual pose. The registers live in the emulator's
own image; pymodbus's SimDevice action copies the image into every read reply and the written
values into the image, so a read always sees the latest scan. Status registers are read-only
(a write gets Modbus exception 2), addresses past the map are undefined (exception 2).

Fault switches: the world's (``world.faults``: protective_stop, emergency_stop,
program_stopped; drop_feedback freezes the whole status block, heartbeat included) and the
emulator's own (:class:`EmulatorFaults`: heartbeat_frozen, unresponsive, exception_code), plus
:meth:`ModbusEmulator.drop_connections` (a controller reboot as the client sees it) and
``close()`` followed by :func:`start` on the same port (a restart).
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
import struct
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal

import numpy as np

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from wocfd import geometry
from wocfd.errors import RobotFaultError, UnreachableError
from wocfd.safety import MotionSpeed
from wocfd.typed import dataclass_from_mapping

log = logging.getLogger(__name__)

#: Function codes the emulator serves: read holding/input, write single/multiple.
SUPPORTED_FUNCTIONS = frozenset({3, 4, 6, 16})


# --- the register map of docs/modbus.md, written from the document -------------------------


class Command(enum.IntEnum):
    """``CMD_CODE`` values."""

    NONE = 0
    MOVE_LINEAR = 1
    STOP = 2
    RESET = 3


class StatusBit(enum.IntFlag):
    """``STATUS`` bits."""

    READY = 1 << 0
    BUSY = 1 << 1
    DONE = 1 << 2
    ERROR = 1 << 3
    PROTECTIVE_STOP = 1 << 4
    EMERGENCY_STOP = 1 << 5


class ErrorCode(enum.IntEnum):
    """``ERROR_CODE`` values."""

    NONE = 0
    UNKNOWN_COMMAND = 1
    INVALID_ARGUMENT = 2
    UNREACHABLE = 3
    NOT_READY = 4
    PROTECTIVE_STOP = 5
    EMERGENCY_STOP = 6
    STOPPED = 7
    INTERNAL = 8


#: field -> (block, offset in the float32 layout, offset in the int16 layout, numbers held);
#: a field holding no numbers is one plain register (docs/modbus.md, "Register map")
LAYOUT = {
    "cmd_code": ("command", 0, 0, 0),
    "target": ("command", 1, 1, 6),
    "speed": ("command", 13, 7, 2),
    "cmd_seq": ("command", 17, 9, 0),
    "status_bits": ("status", 0, 0, 0),
    "ack_seq": ("status", 1, 1, 0),
    "done_seq": ("status", 2, 2, 0),
    "error_code": ("status", 3, 3, 0),
    "heartbeat": ("status", 4, 4, 0),
    "pose": ("status", 5, 5, 6),
}
COMMAND_FIELDS = tuple(n for n, (block, *_) in LAYOUT.items() if block == "command")
STATUS_FIELDS = tuple(n for n, (block, *_) in LAYOUT.items() if block == "status")


@dataclass(frozen=True)
class RegisterMap:
    """The controller's side of docs/modbus.md: where each field is and how numbers are
    encoded; the option names are the document's (the driver's config keys)."""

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
        if not (self.linear_scale_mm > 0.0 and self.angular_scale > 0.0):
            raise ValueError("linear_scale_mm and angular_scale must be positive")
        if not 1 <= self.heartbeat_mask <= 0xFFFF:
            raise ValueError("heartbeat_mask must be 1..65535")
        if self.rotation != "rotvec":
            geometry.euler_to_matrix(self.rotation, (0.0, 0.0, 0.0))   # raises if unknown
        # One memory serves holding and input registers here, so no field may share a
        # register with another, except a masked heartbeat inside STATUS.
        spans = sorted(((self.span(n), n) for n in LAYOUT
                        if n != "heartbeat" or not self.heartbeat_in_status),
                       key=lambda span_name: span_name[0].start)
        for (a, na), (b, nb) in zip(spans, spans[1:]):
            if b.start < a.stop:
                raise ValueError(f"registers overlap: {na} and {nb}")
        if spans[0][0].start < 0 or max(s.stop for s, _ in spans) > 0x10000:
            raise ValueError("addresses must be 0..65535")

    @property
    def width(self) -> int:
        """Registers per number."""
        return 2 if self.encoding == "float32" else 1

    @property
    def heartbeat_in_status(self) -> bool:
        return self.heartbeat_mask != 0xFFFF and \
            self.address("heartbeat") == self.address("status_bits")

    def address(self, name: str) -> int:
        explicit = getattr(self, f"{name}_address")
        if explicit is not None:
            return explicit
        block, float32_offset, int16_offset, _ = LAYOUT[name]
        base = self.command_address if block == "command" else self.status_address
        return base + (float32_offset if self.encoding == "float32" else int16_offset)

    def span(self, name: str) -> range:
        start = self.address(name)
        return range(start, start + max(1, LAYOUT[name][3] * self.width))

    # numbers: kinds has one letter per number, l (mm, mm/s) or a (angle unit, unit/s)
    def encode(self, values, kinds: str) -> list[int]:
        """:raises ValueError: an int16 count out of range"""
        if self.encoding == "int16":
            out = []
            for v, k in zip(values, kinds, strict=True):
                count = round(float(v) / (self.linear_scale_mm if k == "l" else self.angular_scale))
                if not -0x8000 <= count <= 0x7FFF:
                    raise ValueError(f"{v} does not fit a scaled int16")
                out.append(count & 0xFFFF)
            return out
        out = []
        for v in values:
            high, low = struct.unpack(">HH", struct.pack(">f", float(v)))   # ABCD
            words = [high, low] if self.word_order == "big" else [low, high]
            out += [_swap_bytes(w) for w in words] if self.byte_order == "little" else words
        return out

    def decode(self, registers, kinds: str) -> list[float]:
        regs = [int(r) & 0xFFFF for r in registers]
        if self.encoding == "int16":
            return [(r - 0x10000 if r >= 0x8000 else r) *
                    (self.linear_scale_mm if k == "l" else self.angular_scale)
                    for r, k in zip(regs, kinds, strict=True)]
        if self.byte_order == "little":
            regs = [_swap_bytes(r) for r in regs]
        out = []
        for i in range(0, len(regs), 2):
            first, second = regs[i], regs[i + 1]
            high, low = (first, second) if self.word_order == "big" else (second, first)
            out.append(struct.unpack(">f", struct.pack(">HH", high, low))[0])
        return out

    def _angles_out(self, radians) -> list[float]:
        return [math.degrees(a) if self.angle_unit == "deg" else float(a) for a in radians]

    def _angles_in(self, angles) -> list[float]:
        return [math.radians(a) if self.angle_unit == "deg" else float(a) for a in angles]

    def pose_registers(self, base_T_flange: np.ndarray) -> list[int]:
        r = np.asarray(base_T_flange, dtype=float)[:3, :3]
        rot = (geometry.matrix_to_rotvec(r) if self.rotation == "rotvec"
               else geometry.matrix_to_euler(self.rotation, r))
        xyz = [float(v) for v in np.asarray(base_T_flange)[:3, 3]]
        return self.encode(xyz + self._angles_out(rot), "lllaaa")

    def pose_from_registers(self, registers) -> np.ndarray:
        """:raises ValueError: a number that is not finite"""
        values = self.decode(registers, "lllaaa")
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"pose registers hold {values}")
        rot = self._angles_in(values[3:])
        r = (geometry.rotvec_to_matrix(rot) if self.rotation == "rotvec"
             else geometry.euler_to_matrix(self.rotation, rot))
        return geometry.make_transform(r, values[:3])

    def speed_from_registers(self, registers) -> tuple[float, float]:
        """(linear mm/s, angular rad/s), unchecked."""
        linear, angular = self.decode(registers, "la")
        return linear, self._angles_in([angular])[0]


def _swap_bytes(register: int) -> int:
    return ((register & 0xFF) << 8) | (register >> 8)


@dataclass(frozen=True)
class EmulatorSettings:
    """Emulator options besides the register map (``RegisterMap`` fields are accepted too).

    :param time_scale: simulated seconds per wall second when playing a motion
    :param heartbeat_period_s: wall time between heartbeat increments
    :param scan_period_s: wall time between scans when nothing is written
    """

    time_scale: float = 1.0
    heartbeat_period_s: float = 0.05
    scan_period_s: float = 0.005
    #: the register wocfd counts up while it is alive (docs/modbus.md, "When wocfd goes
    #: away"); a running move halts when it has not changed for ``wocfd_heartbeat_timeout_s``
    wocfd_heartbeat_address: int | None = None
    wocfd_heartbeat_timeout_s: float = 1.0

    def __post_init__(self):
        for f in fields(self):
            if f.name != "wocfd_heartbeat_address" and not getattr(self, f.name) > 0.0:
                raise ValueError(f"{f.name} must be positive")


@dataclass
class EmulatorFaults:
    """Switches a test flips from its own thread; the emulator reads them every scan/request."""

    heartbeat_frozen: bool = False     # the controller program hangs: heartbeat stops
    unresponsive: bool = False         # no replies at all (a cable pulled, no RST)
    exception_code: int | None = None  # answer every request with this Modbus exception
    ignore_commands: bool = False      # the program does not look at CMD_SEQ (no ACK)


class ModbusEmulator:
    """A running emulator; use :func:`start`. ``close()`` stops it (idempotent)."""

    def __init__(self, world, host: str, port: int, register_map: RegisterMap,
                 settings: EmulatorSettings):
        self.world = world
        self.map = register_map
        self.settings = settings
        self.faults = EmulatorFaults()
        self.requests: Counter[int] = Counter()   # requests received, by function code
        self.host = host
        self.port = port
        self._size = 1 + max(self.map.span(n).stop - 1 for n in COMMAND_FIELDS + STATUS_FIELDS)
        self.image = [0] * self._size
        self._last_seq = 0
        self._beats = 0
        self.scans = 0                # scans finished: one more has seen every earlier write
        self._motion = None           # (seq, Motion, wall start)
        self._next_beat = 0.0
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"modbus-emulator:{port}",
                                        daemon=True)

    @property
    def connections(self) -> int:
        """Client connections open now."""
        server = getattr(self, "_server", None)
        return len(server.active_connections) if server is not None else 0

    @property
    def moving(self) -> bool:
        """A motion is playing."""
        return self._motion is not None

    @property
    def writes(self) -> int:
        """Write requests (FC6, FC16) received so far."""
        return self.requests[6] + self.requests[16]

    def describe(self) -> str:
        return (f"Modbus/TCP controller emulator on {self.host}:{self.port} "
                f"({self.map.encoding}, any unit id; register map: docs/modbus.md)")

    # lifecycle
    def _start(self, timeout_s: float = 5.0) -> None:
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError(f"Modbus emulator did not start within {timeout_s} s")
        if self._start_error is not None:
            self._thread.join(timeout_s)
            raise self._start_error

    def close(self) -> None:
        """Stop serving, drop every connection, join the thread."""
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop_event.set)
            self._thread.join(5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def restart_program(self, last_seq: int = 0) -> None:
        """The controller program restarts and takes ``last_seq`` as the last sequence number
        it has run (docs/modbus.md: it must take the current CMD_SEQ; 0 is the mistake a
        program makes that would run whatever command block is armed)."""
        self._last_seq = last_seq

    def drop_connections(self) -> None:
        """Close every client connection (the listener stays): a controller reboot as the
        client sees it, without losing the port."""
        def drop():
            for conn in list(self._server.active_connections.values()):
                conn.close()
        self._loop.call_soon_threadsafe(drop)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop_event = asyncio.Event()
        self._wake = asyncio.Event()
        try:
            self._server = ModbusTcpServer(self._device(), address=(self.host, self.port))
            await self._server.serve_forever(background=True)
            self.port = self._server.transport.sockets[0].getsockname()[1]
        except BaseException as err:  # noqa: BLE001 (report any start failure to the starting thread)
            self._start_error = err
            self._started.set()
            return
        self._started.set()
        try:
            while not self._stop_event.is_set():
                try:
                    self._scan(time.monotonic())
                except Exception:  # a bug in a scan must not silently kill the controller
                    log.exception("Modbus emulator: scan failed")
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), self.settings.scan_period_s)
                except asyncio.TimeoutError:
                    pass
        finally:
            await self._server.shutdown()
            await asyncio.sleep(0)

    def _device(self) -> SimDevice:
        readonly = set()
        for name in STATUS_FIELDS:
            readonly.update(self.map.span(name))
        blocks, start = [], 0
        for address in range(1, self._size + 1):   # runs of equal writability
            if address == self._size or (address in readonly) != (start in readonly):
                blocks.append(SimData(start, count=address - start, values=0,
                                      datatype=DataType.REGISTERS, readonly=start in readonly))
                start = address
        # One shared block: holding and input registers are the same memory.
        return SimDevice(id=0, simdata=blocks, action=self._action)

    async def _action(self, function_code, start_address, address, count, registers,
                      set_values):
        """Called by pymodbus for every request, before it answers or applies a write."""
        self.requests[function_code] += 1
        faults = self.faults
        while faults.unresponsive:
            if self._stop_event.is_set():
                return ExcCodes.DEVICE_FAILURE
            await asyncio.sleep(self.settings.scan_period_s)
        if faults.exception_code is not None:
            return ExcCodes(faults.exception_code)
        if function_code not in SUPPORTED_FUNCTIONS:
            return ExcCodes.ILLEGAL_FUNCTION
        offset = address - start_address
        if set_values is None:
            registers[offset:offset + count] = self.image[address:address + count]
        else:
            self.image[address:address + len(set_values)] = [int(v) for v in set_values]
            if address <= self.map.address("cmd_seq") < address + len(set_values):
                self._wake.set()
        return None

    # the controller program
    def _world_flag(self, name: str) -> bool:
        return bool(getattr(getattr(self.world, "faults", None), name, False))

    def _scan(self, now: float) -> None:
        frozen = self._world_flag("drop_feedback")
        if now >= self._next_beat and not (self.faults.heartbeat_frozen or frozen):
            self._beats += 1
            mask = self.map.heartbeat_mask
            lowest = mask & -mask            # count in the masked bits (one bit: a toggle)
            self._set_masked("heartbeat", self._beats * lowest, mask)
            self._next_beat = now + self.settings.heartbeat_period_s
        seq = self.image[self.map.address("cmd_seq")]
        if seq != self._last_seq and not self.faults.ignore_commands:
            self._last_seq = seq
            try:
                command = Command(self.image[self.map.address("cmd_code")])
            except ValueError:
                command = None
            self._execute(seq, command)
        self._watch_wocfd(now)
        self._play(now)
        if not frozen:
            self._publish()
        self.scans += 1

    def _watch_wocfd(self, now: float) -> None:
        """The controller program's half of "when wocfd goes away": a move halts when wocfd's
        heartbeat register has not changed for ``wocfd_heartbeat_timeout_s``."""
        address = self.settings.wocfd_heartbeat_address
        if address is None:
            return
        value = self.image[address]
        if value != getattr(self, "_wocfd_beat", None) or self._motion is None:
            self._wocfd_beat, self._wocfd_beat_seen = value, now
            return
        if now - self._wocfd_beat_seen > self.settings.wocfd_heartbeat_timeout_s:
            log.warning("Modbus emulator: wocfd's heartbeat stopped: halting the move")
            self._halt(ErrorCode.STOPPED)

    def _fault_code(self) -> ErrorCode | None:
        if self._world_flag("emergency_stop"):
            return ErrorCode.EMERGENCY_STOP
        if self._world_flag("protective_stop"):
            return ErrorCode.PROTECTIVE_STOP
        if self._world_flag("program_stopped"):
            return ErrorCode.NOT_READY
        return None

    def _execute(self, seq: int, command: Command | None) -> None:
        self._set("ack_seq", seq)
        if command is None:
            return self._finish(seq, ErrorCode.UNKNOWN_COMMAND)
        if command is Command.STOP:
            self._halt(ErrorCode.STOPPED)
            return self._finish(seq, ErrorCode.NONE)
        if command is Command.RESET:
            return self._finish(seq, ErrorCode.NONE)
        if command is Command.NONE:
            return self._finish(seq, ErrorCode.NONE)
        # MOVE_LINEAR
        fault = self._fault_code()
        if fault is not None or self._motion is not None:
            return self._finish(seq, fault or ErrorCode.NOT_READY)
        try:
            target = self.map.pose_from_registers(self._get("target"))
            linear, angular = self.map.speed_from_registers(self._get("speed"))
            if not (math.isfinite(linear) and math.isfinite(angular)
                    and linear > 0.0 and angular > 0.0):
                raise ValueError(f"bad speed {linear} mm/s, {angular} rad/s")
            motion = self.world.plan_move(target, MotionSpeed(linear, angular))
        except UnreachableError as err:
            log.info("Modbus emulator: move seq %d refused: %s", seq, err)
            return self._finish(seq, ErrorCode.UNREACHABLE)
        except RobotFaultError:   # a fault switched on since _fault_code looked
            return self._finish(seq, self._fault_code() or ErrorCode.NOT_READY)
        except ValueError as err:
            log.info("Modbus emulator: move seq %d refused: %s", seq, err)
            return self._finish(seq, ErrorCode.INVALID_ARGUMENT)
        except Exception:
            log.exception("Modbus emulator: planning move seq %d failed", seq)
            return self._finish(seq, ErrorCode.INTERNAL)
        self._motion = (seq, motion, time.monotonic())
        self._set("error_code", ErrorCode.NONE)

    def _play(self, now: float) -> None:
        if self._motion is None:
            return
        seq, motion, start = self._motion
        fault = self._fault_code()
        if fault is not None:
            self._halt(fault)
            return
        if (now - start) * self.settings.time_scale >= motion.duration_s + motion.settle_s:
            self.world.arrive(motion)
            self._motion = None
            self._finish(seq, ErrorCode.NONE)

    def _halt(self, reason: ErrorCode) -> None:
        """Stop the current motion where it is now; it ends with ``reason``."""
        if self._motion is None:
            return
        seq, motion, start = self._motion
        t = min((time.monotonic() - start) * self.settings.time_scale, motion.duration_s)
        self.world.halt(motion, t)
        self._motion = None
        self._finish(seq, reason)

    def _finish(self, seq: int, error: ErrorCode) -> None:
        self._set("done_seq", seq)
        self._set("error_code", error)

    def _publish(self) -> None:
        bits = StatusBit(0)
        if not self._world_flag("program_stopped"):
            bits |= StatusBit.READY
        if self._motion is not None:
            bits |= StatusBit.BUSY
            seq, motion, start = self._motion
            t = min((time.monotonic() - start) * self.settings.time_scale, motion.duration_s)
            pose = motion.pose_at(t)
        else:
            pose = self.world.reported_pose()
            if self.image[self.map.address("done_seq")]:
                bits |= (StatusBit.ERROR if self.image[self.map.address("error_code")]
                         else StatusBit.DONE)
        if self._world_flag("protective_stop"):
            bits |= StatusBit.PROTECTIVE_STOP
        if self._world_flag("emergency_stop"):
            bits |= StatusBit.EMERGENCY_STOP
        self._set_masked("status_bits", int(bits),
                         ~self.map.heartbeat_mask if self.map.heartbeat_in_status else 0xFFFF)
        self._put("pose", self.map.pose_registers(pose))

    def _get(self, name: str) -> list[int]:
        return [self.image[a] for a in self.map.span(name)]

    def _put(self, name: str, values: list[int]) -> None:
        span = self.map.span(name)
        self.image[span.start:span.stop] = values

    def _set(self, name: str, value: int) -> None:
        self.image[self.map.address(name)] = int(value) & 0xFFFF

    def _set_masked(self, name: str, value: int, mask: int) -> None:
        """Write the ``mask`` bits of a register, keeping the others (a heartbeat bit may
        live in STATUS)."""
        address = self.map.address(name)
        mask &= 0xFFFF
        self.image[address] = (self.image[address] & ~mask & 0xFFFF) | (int(value) & mask)


def start(world, host: str = "127.0.0.1", port: int = 0,
          options: Mapping[str, Any] | None = None) -> ModbusEmulator:
    """Start a Modbus/TCP controller emulator for ``world`` in a background thread.

    :param port: 0 picks a free port; read it back from the handle's ``port``
    :param options: ``EmulatorSettings`` and ``RegisterMap`` keys (as in a YAML mapping)
    :raises ConfigError: an unknown or mistyped option
    """
    options = dict(options or {})
    map_keys = {f.name for f in fields(RegisterMap)}
    register_map = dataclass_from_mapping(
        RegisterMap, {k: v for k, v in options.items() if k in map_keys},
        file="<modbus emulator options>", key="modbus")
    settings = dataclass_from_mapping(
        EmulatorSettings, {k: v for k, v in options.items() if k not in map_keys},
        file="<modbus emulator options>", key="modbus")
    emulator = ModbusEmulator(world, host, port, register_map, settings)
    emulator._start()
    return emulator
