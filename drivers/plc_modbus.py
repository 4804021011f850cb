"""The Modbus/TCP server face: wocfd as the Modbus server of a PLC (register map and handshake:
``docs/plc.md``).

Not to be confused with :mod:`wocfd.drivers.modbus`, where wocfd is the Modbus *client* of a
robot controller. Here the PLC writes a request (sequence number, command, work object, the
daemon's session number) into the command block and reads back the acknowledgement, the run's
state, progress and error code, VERIFY's drift and verdict and the stored frame (float32 and
scaled int32, high word first). Requests go through the daemon's
:class:`~wocfd.faces.FaceBackend`, so the command port's rules apply unchanged: one run at a
time, the same two-digit error codes, nothing moves without a new request.

pymodbus's server answers on the daemon's event loop; its SimDevice action hook sees every
request before it is answered: a read gets the latest status computed at that moment, a write
outside the command block gets exception 2 (illegal data address) and changes nothing.
"""

from __future__ import annotations

import datetime as _dt
import enum
import logging
import math
import secrets
import struct
import time
from pathlib import Path

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from wocfd import geometry
from wocfd.errors import CommandError, ErrorCode, StoreError
from wocfd.faces import Face, FaceBackend, PlcConfig
from wocfd.server import parse_wobj, peer_allowed
from wocfd.store import atomic_write, make_dirs

log = logging.getLogger(__name__)

MAP_VERSION = 1

# --- the register map (docs/plc.md; 0-based protocol addresses) ------------------------------
# command block: the only writable registers
CMD_SEQ, CMD_CODE, CMD_WOBJ, CMD_SESSION, SEL_WOBJ = range(5)
COMMAND_BLOCK = range(5)
# status block
VERSION, SESSION, ACK_SEQ, ACK_CODE, STATE, FLAGS = range(10, 16)
RUN_SEQ, RUN_CODE, RUN_WOBJ, PROGRESS, RUN_ERROR, STEP, VERDICT = range(16, 23)
DRIFT_MM_F, DRIFT_DEG_F, DRIFT_UM_I, DRIFT_DEG_I = 24, 26, 28, 30
# result block
RES_WOBJ, RES_STATUS = 40, 41
FRAME_F = 42           # x, y, z mm, roll, pitch, yaw deg: 6 float32
FRAME_I = 54           # x, y, z um, roll, pitch, yaw 1e-4 deg: 6 int32
UNC_MM_F, UNC_DEG_F, RESID_MM_F = 66, 68, 70
UNC_UM_I, UNC_DEG_I, RESID_UM_I = 72, 74, 76
TIME_U = 78            # the result's time, Unix seconds UTC: uint32
SIZE = 80

#: function codes served: read holding/input registers (the same memory), write single/multiple
SUPPORTED_FUNCTIONS = frozenset({3, 4, 6, 16})
#: an int32 register pair whose value does not fit
INT32_INVALID = -2**31


class Request(enum.IntEnum):
    """Values of CMD_CODE (and RUN_CODE)."""

    CAL = 1
    CAL_FULL = 2
    VERIFY = 3
    ABORT = 4


class State(enum.IntEnum):
    """Values of STATE: the command port's STATUS states."""

    IDLE = 0
    BUSY = 1
    DONE = 2
    ERROR = 3
    NOTREADY = 4


class Flag(enum.IntFlag):
    """Bits of FLAGS, for ladder logic."""

    READY = 1 << 0          # a CAL or VERIFY would be accepted now (not busy, devices ready)
    BUSY = 1 << 1
    DONE = 1 << 2           # the shown run ended well
    ERROR = 1 << 3          # the shown run failed: RUN_ERROR says why
    NOTREADY = 1 << 4
    ROBOT_NOT_READY = 1 << 5
    CAMERA_NOT_READY = 1 << 6
    VERIFY_PASS = 1 << 7
    VERIFY_FAIL = 1 << 8
    DISK_NOT_READY = 1 << 9   # the state directory is full or read-only


#: values of STEP: the engine's state during a run
STEPS = {"CAMERA_ORIENTATION": 1, "VIRTUAL_TCP": 2, "SECOND_VIEW": 3, "POINTS": 4, "FRAME": 5}
STEP_OTHER = 99


# --- encoding (pure) -------------------------------------------------------------------------

def float32_words(value: float) -> list[int]:
    """IEEE 754 single precision as two registers, high word first (``ABCD``)."""
    raw = struct.pack(">f", value)
    return [int.from_bytes(raw[0:2], "big"), int.from_bytes(raw[2:4], "big")]


def int32_words(value: float, scale: float) -> list[int]:
    """``round(value * scale)`` as a two's-complement int32, high word first;
    :data:`INT32_INVALID` when it does not fit or is not finite."""
    scaled = value * scale
    number = round(scaled) if math.isfinite(scaled) else INT32_INVALID
    if not -2**31 < number < 2**31:
        number = INT32_INVALID
    raw = struct.pack(">i", number)
    return [int.from_bytes(raw[0:2], "big"), int.from_bytes(raw[2:4], "big")]


def uint32_words(value: int) -> list[int]:
    value = max(0, min(int(value), 2**32 - 1))
    return [value >> 16, value & 0xFFFF]


def next_session(previous: int) -> int:
    """A random session number in 1..65535 that differs from ``previous``."""
    while True:
        session = 1 + secrets.randbelow(65535)
        if session != previous:
            return session


# --- the face --------------------------------------------------------------------------------

class ModbusFace(Face):
    """The Modbus/TCP server face (config section ``plc:``)."""

    title = "Modbus/TCP"

    #: refused writes and connections are logged at most this often (a PLC may repeat them)
    log_interval_s = 10.0

    def __init__(self, backend: FaceBackend, settings: PlcConfig):
        super().__init__(backend, settings)
        self.image = [0] * SIZE
        self.session = 0
        self._job = None          # the run this face started, and the request number
        self._job_seq = 0
        self._job_request = Request.CAL
        self._result_key: tuple | None = None
        self._server: _Server | None = None
        self._last_logged: dict[str, float] = {}

    # lifecycle
    async def start(self) -> None:
        self.session = self._new_session()
        self.image[VERSION] = MAP_VERSION
        self.image[SESSION] = self.session
        devices = [SimDevice(id=unit, simdata=[SimData(0, count=SIZE, values=0,
                                                       datatype=DataType.REGISTERS)],
                             action=self._action)
                   for unit in sorted({self.settings.unit, 255})]
        if not log.isEnabledFor(logging.DEBUG):  # "Server listening." and the like
            logging.getLogger("pymodbus").setLevel(logging.WARNING)
        self._server = _Server(devices, address=(self.settings.bind, self.settings.port),
                               allowed=self._allowed)
        try:
            await self._server.serve_forever(background=True)
        except RuntimeError as err:  # pymodbus's word for a port it could not bind
            await self.close()
            raise OSError(f"cannot listen on {self.settings.bind}:{self.settings.port} "
                          f"({err})") from err
        log.info("Modbus/TCP face: unit %d, session %d, register map %d (docs/plc.md)",
                 self.settings.unit, self.session, MAP_VERSION)

    async def close(self) -> None:
        if self._server is not None:
            server, self._server = self._server, None
            await server.shutdown()

    @property
    def address(self) -> tuple[str, int]:
        assert self._server is not None and self._server.transport is not None
        return self._server.transport.sockets[0].getsockname()[:2]

    def _new_session(self) -> int:
        """A session number other than the last run's, so that a PLC that repeats its last
        write to a restarted daemon does not start that request again."""
        path = Path(self.backend.config.state_dir) / "faces" / "modbus-session"
        try:
            previous = int(path.read_text().strip())
        except (OSError, ValueError):
            previous = 0
        session = next_session(previous)
        try:
            make_dirs(path.parent)
            atomic_write(path, f"{session}\n".encode("ascii"))
        except OSError as err:
            log.warning("cannot record the Modbus session number in %s: %s", path, err)
        return session

    def _allowed(self, host: str) -> bool:
        if peer_allowed(host, self.backend.config.server.networks):
            return True
        self._log_limited("peer", "refused Modbus client %s: not in the allowed networks "
                          "(server.allow)", host)
        return False

    def _log_limited(self, kind: str, message: str, *args) -> None:
        now = time.monotonic()
        if now - self._last_logged.get(kind, -math.inf) >= self.log_interval_s:
            self._last_logged[kind] = now
            log.warning(message, *args)

    # every request
    async def _action(self, function_code, start_address, address, count, registers,
                      set_values):
        if function_code not in SUPPORTED_FUNCTIONS:
            self._log_limited("function", "Modbus: function code %d refused (exception 1)",
                              function_code)
            return ExcCodes.ILLEGAL_FUNCTION
        offset = address - start_address
        if set_values is None:
            self._refresh()
            registers[offset:offset + count] = self.image[address:address + count]
            return None
        values = [int(v) & 0xFFFF for v in set_values]
        if not (address >= COMMAND_BLOCK.start and
                address + len(values) <= COMMAND_BLOCK.stop):
            self._log_limited("write", "Modbus: write of %d register(s) at %d refused: "
                              "outside the command block 0-4 (exception 2)", len(values),
                              address)
            return ExcCodes.ILLEGAL_ADDRESS
        self.image[address:address + len(values)] = values
        if address <= CMD_SEQ < address + len(values):
            self._on_sequence(self.image[CMD_SEQ])
        return None

    # the handshake
    def _on_sequence(self, seq: int) -> None:
        if seq == 0:
            if self.image[ACK_SEQ] != 0:
                log.info("Modbus: CMD_SEQ 0: handshake reset (ACK_SEQ was %d)",
                         self.image[ACK_SEQ])
            self.image[ACK_SEQ] = 0
            self.image[ACK_CODE] = 0
            return
        if seq == self.image[ACK_SEQ]:
            return  # the same request written again: it was answered already
        code = 0
        try:
            self._execute(seq)
        except CommandError as err:
            code = int(err.code)
            log.warning("Modbus request %d refused: %s %s", seq, err.code, err.text)
        except StoreError as err:
            code = int(err.code)
            log.error("Modbus request %d: %s", seq, err)
        except Exception:
            code = int(ErrorCode.INTERNAL)
            log.exception("Modbus request %d: internal error", seq)
        self.image[ACK_SEQ] = seq
        self.image[ACK_CODE] = code
        self._refresh()

    def _execute(self, seq: int) -> None:
        if self.image[CMD_SESSION] != self.session:
            raise CommandError(ErrorCode.INVALID_ARGUMENT,
                               f"session {self.image[CMD_SESSION]} is not this daemon's "
                               f"({self.session}); read SESSION")
        try:
            request = Request(self.image[CMD_CODE])
        except ValueError:
            raise CommandError(ErrorCode.UNKNOWN_COMMAND,
                               f"unknown command code {self.image[CMD_CODE]}") from None
        if request is Request.ABORT:
            log.info("Modbus request %d: ABORT", seq)
            self.backend.abort(f"Modbus ABORT (request {seq})")
            return
        wobj = parse_wobj(str(self.image[CMD_WOBJ]), self.backend.work_object_ids())
        verb = "VERIFY" if request is Request.VERIFY else "CAL"
        log.info("Modbus request %d: %s work object %d", seq, request.name, wobj)
        job = self.backend.start_job(verb, wobj, full=request is Request.CAL_FULL)
        self._job, self._job_seq, self._job_request = job, seq, request

    # what a read sees
    def _refresh(self) -> None:
        image = self.image
        status = self.backend.status()
        last = self.backend.last_job
        image[STATE] = State[status.state]
        flags = Flag(0)
        if status.state == "BUSY":
            flags |= Flag.BUSY
            mine = self._job is not None and not self._job.done.is_set()
            image[RUN_SEQ] = self._job_seq if mine else 0
            image[RUN_CODE] = (self._job_request if mine else
                               Request.VERIFY if status.verb == "VERIFY" else Request.CAL)
            image[RUN_WOBJ] = status.wobj
            image[PROGRESS] = max(0, min(100, int(status.percent)))
            image[RUN_ERROR] = 0
            image[STEP] = STEPS.get(status.step, STEP_OTHER if status.step else 0)
            self._show_verify(None)
        elif last is not None:
            mine = last is self._job
            image[RUN_SEQ] = self._job_seq if mine else 0
            image[RUN_CODE] = (self._job_request if mine else
                               Request.VERIFY if last.verb == "VERIFY" else
                               Request.CAL_FULL if getattr(last, "full", False) else Request.CAL)
            image[RUN_WOBJ] = last.wobj
            image[PROGRESS] = 100 if last.code is None else \
                max(0, min(100, int(getattr(last, "percent", 0))))
            image[RUN_ERROR] = 0 if last.code is None else int(last.code)
            image[STEP] = 0
            flags |= Flag.DONE if last.code is None else Flag.ERROR
            verified = last.verb == "VERIFY" and last.code is None
            self._show_verify(last if verified else None)
            if verified:
                flags |= Flag.VERIFY_PASS if last.passed else Flag.VERIFY_FAIL
        else:
            for reg in (RUN_SEQ, RUN_CODE, RUN_WOBJ, PROGRESS, RUN_ERROR, STEP):
                image[reg] = 0
            self._show_verify(None)
        if status.state == "NOTREADY":
            flags |= Flag.NOTREADY
            if "robot" in status.missing:
                flags |= Flag.ROBOT_NOT_READY
            if "camera" in status.missing:
                flags |= Flag.CAMERA_NOT_READY
            if "disk" in status.missing:
                flags |= Flag.DISK_NOT_READY
        elif status.state != "BUSY":
            flags |= Flag.READY
        image[FLAGS] = int(flags)
        self._refresh_result(image[SEL_WOBJ] or image[RUN_WOBJ], last)

    def _show_verify(self, job) -> None:
        image = self.image
        if job is None:
            image[VERDICT] = 0
            image[DRIFT_MM_F:DRIFT_DEG_I + 2] = [0] * 8
            return
        image[VERDICT] = 1 if job.passed else 2
        image[DRIFT_MM_F:DRIFT_MM_F + 2] = float32_words(job.drift_mm)
        image[DRIFT_DEG_F:DRIFT_DEG_F + 2] = float32_words(job.drift_deg)
        image[DRIFT_UM_I:DRIFT_UM_I + 2] = int32_words(job.drift_mm, 1000.0)
        image[DRIFT_DEG_I:DRIFT_DEG_I + 2] = int32_words(job.drift_deg, 10000.0)

    def _refresh_result(self, wobj: int, last) -> None:
        key = (wobj, id(last))
        if key == self._result_key:
            return
        self._result_key = key
        image = self.image
        image[RES_WOBJ] = wobj
        image[FRAME_F:SIZE] = [0] * (SIZE - FRAME_F)
        if wobj == 0:
            image[RES_STATUS] = int(ErrorCode.NO_RESULT)
            return
        try:
            parse_wobj(str(wobj), self.backend.work_object_ids())
            stored = self.backend.current_result(wobj)
        except CommandError as err:
            image[RES_STATUS] = int(err.code)
            return
        except StoreError as err:
            log.error("Modbus result block: %s", err)
            image[RES_STATUS] = int(err.code)
            return
        if stored is None:
            image[RES_STATUS] = int(ErrorCode.NO_RESULT)
            return
        xyz, rpy = geometry.pose_to_xyz_rpy_deg(stored.base_T_wobj)
        details = stored.details or {}
        unc_mm = float(details.get("uncertainty_mm", math.nan))
        unc_deg = float(details.get("uncertainty_deg", math.nan))
        resid_mm = float(details.get("residual_mm", math.nan))
        floats = [*xyz, *rpy]
        for i, v in enumerate(floats):
            image[FRAME_F + 2 * i:FRAME_F + 2 * i + 2] = float32_words(v)
            image[FRAME_I + 2 * i:FRAME_I + 2 * i + 2] = int32_words(v, 1000.0 if i < 3
                                                                     else 10000.0)
        image[UNC_MM_F:UNC_MM_F + 2] = float32_words(unc_mm)
        image[UNC_DEG_F:UNC_DEG_F + 2] = float32_words(unc_deg)
        image[RESID_MM_F:RESID_MM_F + 2] = float32_words(resid_mm)
        image[UNC_UM_I:UNC_UM_I + 2] = int32_words(unc_mm, 1000.0)
        image[UNC_DEG_I:UNC_DEG_I + 2] = int32_words(unc_deg, 10000.0)
        image[RESID_UM_I:RESID_UM_I + 2] = int32_words(resid_mm, 1000.0)
        try:
            stamp = _dt.datetime.fromisoformat(stored.time_utc).timestamp()
        except ValueError:
            stamp = 0
        image[TIME_U:TIME_U + 2] = uint32_words(stamp)
        image[RES_STATUS] = 0


class _Handler(ServerRequestHandler):
    """One client connection; closed at once when the peer is not allowed."""

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        peer = transport.get_extra_info("peername") or ("?", 0)
        if not self.server.allowed(str(peer[0])):
            self.close()


class _Server(ModbusTcpServer):
    def __init__(self, devices, *, address, allowed):
        self.allowed = allowed
        super().__init__(devices, address=address)

    def callback_new_connection(self):
        return _Handler(self, self.trace_packet, self.trace_pdu, self.trace_connect)
