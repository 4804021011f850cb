"""The TCP command port: line framing, request parsing, reply formatting and the listener.

The protocol (``docs/protocol.md``): one ASCII line in, exactly one line out,
``OK,<VERB>[,<field>...]`` or ``ER,<VERB>,<nn>,<text>``; ``POSE`` answers with a tuple a UR
program reads with ``socket_read_ascii_float(7)``. Framing, parsing and formatting are pure
functions; :class:`CommandProcessor` maps requests onto a :class:`Backend` (the daemon), and
:class:`CommandServer` is the asyncio listener around it.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import logging
import math
import os
import re
import socket
import time
from collections.abc import Collection, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from . import PROTOCOL_VERSION, __version__, conventions, geometry
from .errors import CommandError, ErrorCode, StoreError

log = logging.getLogger(__name__)

MAX_LINE = 256
TERMINATOR_BYTES = b"\r\n\0"
VERBS = ("PING", "STATUS", "CAL", "CALW", "RESULT", "POSE", "FRAME", "QUALITY", "VERIFY",
         "ABORT", "HELP")

_ALIASES = {"CALIBRATE": "CAL", "VERSION": "PING"}
_FILLER = {"WORK", "OBJECT", "WOBJ"}
_VERB_ECHO = re.compile(r"[A-Z][A-Z0-9_]{0,15}")
_NUMBER = re.compile(r"[0-9]{1,6}(\.[0-9]{1,6})?")
_MAX_TIMEOUT_S = 86400.0
_REPLY_LIMIT = 79  # ABB RAPID strings hold 80 characters


# --- framing ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Rejected:
    """Input that is not a request: ``reason`` is the reply text, ``data`` what was seen."""

    reason: str
    data: bytes
    length: int


class LineSplitter:
    """Splits a byte stream into request lines: a line ends at LF, CR, CRLF or NUL; empty lines
    are dropped; a line longer than ``limit`` bytes is rejected once, the moment it overflows,
    and discarded up to its terminator (the buffer never grows beyond ``limit``)."""

    def __init__(self, limit: int = MAX_LINE):
        self.limit = limit
        self._buf = bytearray()
        self._discarding = 0  # bytes of an over-long line discarded so far

    @property
    def pending(self) -> bool:
        """Part of a line was received and its end not yet."""
        return bool(self._buf) or bool(self._discarding)

    def feed(self, data: bytes) -> list[bytes | Rejected]:
        out: list[bytes | Rejected] = []
        start = 0
        n = len(data)
        while start < n:
            end = _find_terminator(data, start)
            piece = data[start:n if end < 0 else end]
            if self._discarding:
                self._discarding += len(piece)
            else:
                self._buf += piece
                if len(self._buf) > self.limit:
                    out.append(Rejected("line too long", bytes(self._buf[:64]), -1))
                    self._discarding = len(self._buf)
                    self._buf.clear()
            if end < 0:
                break
            if self._discarding:
                self._discarding = 0
            elif self._buf:
                line = bytes(self._buf)
                self._buf.clear()
                out.append(_check_ascii(line))
            start = end + 1
        return out


def _find_terminator(data: bytes, start: int) -> int:
    hits = [i for i in (data.find(b"\n", start), data.find(b"\r", start),
                        data.find(b"\0", start)) if i >= 0]
    return min(hits) if hits else -1


def _check_ascii(line: bytes) -> bytes | Rejected:
    if any(b > 0x7E or (b < 0x20 and b != 0x09) for b in line):
        return Rejected("not ASCII", line[:64], len(line))
    return line


def quote(data: bytes, length: int | None = None) -> str:
    """Input as it may appear in a log line: escaped, cut at 64 bytes, with its full length."""
    text = repr(bytes(data[:64]))[1:]
    total = len(data) if length is None else length
    if total < 0:
        return f"{text} ... (more than {MAX_LINE} bytes)"
    return text if total <= 64 else f"{text} ... ({total} bytes)"


# --- parsing ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Request:
    verb: str
    args: tuple[str, ...]
    raw: bytes = b""


def parse_request(line: bytes) -> Request:
    """A request from one ASCII line (no terminator): fields separated by commas and/or
    whitespace, keywords case-insensitive, a few long forms for people at a terminal.

    :raises CommandError: an empty field (code 03)
    """
    text = line.decode("ascii").strip()
    tokens: list[str] = []
    for part in text.split(","):
        words = part.split()
        if not words:
            raise CommandError(ErrorCode.INVALID_ARGUMENT, "empty field")
        tokens.extend(words)
    tokens = [t.upper() for t in tokens]
    if tokens[0] == "GET" and len(tokens) > 1:
        tokens = tokens[1:]
    verb = _ALIASES.get(tokens[0], tokens[0])
    args = tuple(t for t in tokens[1:] if t not in _FILLER)
    return Request(verb, args, line)


def echo_verb(verb: str) -> str:
    return verb if _VERB_ECHO.fullmatch(verb) else "?"


def parse_wobj(text: str, known: Collection[int]) -> int:
    """:raises CommandError: not a number (03) or not a configured work object (03)"""
    if not text.isdigit() or len(text) > 4:
        raise CommandError(ErrorCode.INVALID_ARGUMENT, "work object must be a number")
    wobj = int(text)
    if wobj not in known:
        raise CommandError(ErrorCode.INVALID_ARGUMENT, f"no work object {wobj}")
    return wobj


def parse_timeout(text: str) -> float:
    """A positive fixed-point number of seconds (no sign, exponent, inf or nan).

    :raises CommandError: (03)
    """
    if not _NUMBER.fullmatch(text):
        raise CommandError(ErrorCode.INVALID_ARGUMENT, "timeout must be seconds (e.g. 120)")
    value = float(text)
    if not 0.0 < value <= _MAX_TIMEOUT_S:
        raise CommandError(ErrorCode.INVALID_ARGUMENT,
                           f"timeout must be in (0, {_MAX_TIMEOUT_S:.0f}] s")
    return value


# --- formatting ------------------------------------------------------------------------------

def fixed(value: float, decimals: int) -> str:
    """Fixed-point, '.' decimal point, no exponent, no '-0': independent of any locale."""
    if not math.isfinite(value):
        raise ValueError(f"cannot send {value!r} as a number")
    text = f"{value:.{decimals}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def ok(verb: str, *fields: object) -> str:
    return ",".join(["OK", verb, *(str(f) for f in fields)])


def er(verb: str, code: ErrorCode, text: str = "") -> str:
    reply = ",".join(["ER", verb, code] + ([text.replace(",", ";")] if text else []))
    return cut_text(reply)


def cut_text(text: str, limit: int = _REPLY_LIMIT) -> str:
    """``text`` in ``limit`` characters: a longer one ends at a word, before a parenthesis it
    cannot close (the log has the whole message)."""
    if len(text) <= limit:
        return text
    cut = text[:limit + 1]                 # the character after the limit says if a word ends
    space = cut.rfind(" ")
    cut = cut[:space] if space > limit // 2 else cut[:limit]
    opened = cut.rfind("(")
    if opened > cut.rfind(")") and opened > limit // 2:
        cut = cut[:opened]
    return cut.rstrip(" ;:-(")


def pose_tuple(base_T_wobj: np.ndarray | None, status: int = 0) -> str:
    """``(status,x,y,z,rx,ry,rz)``: metres and a rotation vector in radians (UR ``p[...]``);
    on error ``(status,0,0,0,0,0,0)``."""
    if base_T_wobj is None or status != 0:
        return f"({int(status)},0,0,0,0,0,0)"
    xyz_m = geometry.translation(base_T_wobj) / 1000.0
    rotvec = geometry.matrix_to_rotvec(base_T_wobj[:3, :3])
    return "(" + ",".join(["0"] + [fixed(v, 6) for v in (*xyz_m, *rotvec)]) + ")"


def result_fields(base_T_wobj: np.ndarray) -> list[str]:
    """x, y, z in mm (3 decimals) and roll, pitch, yaw in degrees (4 decimals), with
    R = Rz(yaw) Ry(pitch) Rx(roll) as in the config file."""
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(base_T_wobj)
    return [fixed(v, 3) for v in xyz] + [fixed(v, 4) for v in rpy]


def _looks_like_pose(item: bytes | Rejected) -> bool:
    """A line meant as POSE (whatever else is wrong with it): its reply must be a tuple, the
    only thing a UR program's ``socket_read_ascii_float`` can read."""
    data = item.data if isinstance(item, Rejected) else item
    head = bytes(data[:16]).lstrip().upper()
    return head.startswith(b"POSE") and head[4:5] in (b"", b",", b" ", b"\t")


def safe_reply(reply: str, pose: bool = False) -> str:
    """Every reply as the protocol promises it: printable ASCII, at most 79 characters. A text
    from elsewhere (a URL, an OS message) has its other characters replaced by ``?``; an OK
    reply that does not fit (an absurd stored value) becomes an error, never a cut number."""
    text = "".join(c if " " <= c <= "~" else "?" for c in reply)
    if len(text) <= _REPLY_LIMIT:
        return text
    if pose or text.startswith("("):
        return pose_tuple(None, int(ErrorCode.STORE_UNREADABLE))
    if text.startswith("ER,"):
        return cut_text(text)
    verb = echo_verb(text.split(",")[1] if text.count(",") else "?")
    log.error("reply to %s does not fit in %d characters: %s...", verb, _REPLY_LIMIT,
              text[:100])
    return er(verb, ErrorCode.STORE_UNREADABLE, "stored value out of range; see log")


def frame_reply(wobj: int, convention: conventions.Convention, base_T_wobj: np.ndarray) -> str:
    """``OK,FRAME,<wobj>,<numbers>`` in ``convention`` (:mod:`wocfd.conventions`)."""
    return ok("FRAME", wobj, *conventions.format_pose(convention, base_T_wobj))


# --- what the processor needs from the daemon -----------------------------------------------

@dataclass
class Status:
    """What STATUS reports. ``state``: IDLE, BUSY, DONE, ERROR or NOTREADY."""

    state: str
    verb: str = ""
    wobj: int = 0
    percent: int = 0
    step: str = ""
    code: ErrorCode | str = ""
    missing: tuple[str, ...] = ()

    def fields(self) -> list[str]:
        if self.state == "BUSY":
            return [self.state, self.verb, str(self.wobj), str(self.percent)] + \
                ([self.step] if self.step else [])
        if self.state == "DONE":
            return [self.state, self.verb, str(self.wobj)]
        if self.state == "ERROR":
            return [self.state, self.verb, str(self.wobj), self.code]
        if self.state == "NOTREADY":
            return [self.state, "+".join(self.missing)]
        return [self.state]


@dataclass
class JobView:
    """A job as the command port sees it. ``code`` is None on success; VERIFY fills
    ``drift_mm``, ``drift_deg`` and ``passed``."""

    verb: str
    wobj: int
    code: ErrorCode | None = None
    message: str = ""
    drift_mm: float = 0.0
    drift_deg: float = 0.0
    passed: bool = False
    done: asyncio.Event = field(default_factory=asyncio.Event)


class Backend(Protocol):
    def status(self) -> Status: ...

    def work_object_ids(self) -> Collection[int]: ...

    def start_job(self, verb: str, wobj: int, *, full: bool) -> JobView:
        """Start a CAL or VERIFY run in the background.

        :raises CommandError: busy (04), not ready (05), no result to verify (06) ...
        """

    def abort(self, reason: str) -> bool: ...

    def current_result(self, wobj: int):
        """The stored frame (``.base_T_wobj``) or None. :raises StoreError:"""

    @property
    def verify_timeout_s(self) -> float: ...


# --- the processor ---------------------------------------------------------------------------

class CommandProcessor:
    """Turns one request line into one reply line."""

    def __init__(self, backend: Backend):
        self.backend = backend

    async def handle(self, item: bytes | Rejected, peer: str = "?") -> str:
        """The reply to one line: always ASCII and at most 79 characters."""
        reply = await self._handle(item, peer)
        return safe_reply(reply, _looks_like_pose(item))

    async def _handle(self, item: bytes | Rejected, peer: str) -> str:
        if isinstance(item, Rejected):
            log.warning("client %s: rejected input (%s): %s", peer, item.reason,
                        quote(item.data, item.length))
            if _looks_like_pose(item):
                return pose_tuple(None, int(ErrorCode.BAD_LINE))
            return er("?", ErrorCode.BAD_LINE, item.reason)
        try:
            request = parse_request(item)
        except CommandError as err:
            log.warning("client %s: rejected %s: %s", peer, quote(item), err.text)
            if _looks_like_pose(item):
                return pose_tuple(None, int(err.code))
            return er("?", err.code, err.text)
        verb = request.verb
        handler = getattr(self, f"_do_{verb.lower()}", None) if verb in VERBS else None
        if handler is None:
            log.warning("client %s: unknown command %s", peer, quote(item))
            return er(echo_verb(verb), ErrorCode.UNKNOWN_COMMAND,
                      "unknown command; HELP lists them")
        log.log(logging.INFO if verb in ("CAL", "CALW", "VERIFY", "ABORT") else logging.DEBUG,
                "client %s: %s", peer, quote(item))
        try:
            return await handler(request)
        except CommandError as err:
            if err.code in (ErrorCode.WRONG_ARGUMENT_COUNT, ErrorCode.INVALID_ARGUMENT):
                log.warning("client %s: rejected %s: %s", peer, quote(item), err.text)
            if verb == "POSE":
                return pose_tuple(None, int(err.code))
            return er(verb, err.code, err.text)
        except StoreError as err:
            log.error("client %s: %s: %s", peer, verb, err)
            if verb == "POSE":
                return pose_tuple(None, int(err.code))
            return er(verb, err.code, "stored result unreadable; see log")
        except Exception:
            log.exception("client %s: internal error handling %s", peer, quote(item))
            if verb == "POSE":
                return pose_tuple(None, int(ErrorCode.INTERNAL))
            return er(verb, ErrorCode.INTERNAL, "internal error; see log")

    @staticmethod
    def _arity(request: Request, least: int, most: int) -> None:
        if not least <= len(request.args) <= most:
            want = str(least) if least == most else f"{least}-{most}"
            raise CommandError(ErrorCode.WRONG_ARGUMENT_COUNT,
                               f"takes {want} argument{'s' if most != 1 else ''}")

    def _full_flag(self, args: Iterable[str]) -> bool:
        flags = list(args)
        if any(f != "FULL" for f in flags):
            raise CommandError(ErrorCode.INVALID_ARGUMENT,
                               f"unknown option {flags[0][:12]}; only FULL")
        return bool(flags)

    async def _do_ping(self, request: Request) -> str:
        self._arity(request, 0, 0)
        return ok("PING", "wocfd", __version__, f"proto={PROTOCOL_VERSION}")

    async def _do_help(self, request: Request) -> str:
        self._arity(request, 0, 1)
        return ok("HELP", " ".join(VERBS))

    async def _do_status(self, request: Request) -> str:
        self._arity(request, 0, 0)
        return ok("STATUS", *self.backend.status().fields())

    async def _do_abort(self, request: Request) -> str:
        self._arity(request, 0, 0)
        self.backend.abort("ABORT command")
        return ok("ABORT")

    async def _do_cal(self, request: Request) -> str:
        self._arity(request, 1, 2)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        full = self._full_flag(request.args[1:])
        self.backend.start_job("CAL", wobj, full=full)
        return ok("CAL", wobj)

    async def _do_calw(self, request: Request) -> str:
        self._arity(request, 2, 3)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        timeout = parse_timeout(request.args[1])
        full = self._full_flag(request.args[2:])
        job = self.backend.start_job("CAL", wobj, full=full)
        await self._wait(job, timeout, "CALW")
        if job.code is not None:
            raise CommandError(job.code, job.message or ErrorCode(job.code).text)
        return ok("CALW", wobj)

    async def _do_verify(self, request: Request) -> str:
        self._arity(request, 1, 2)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        timeout = (parse_timeout(request.args[1]) if len(request.args) > 1
                   else self.backend.verify_timeout_s)
        job = self.backend.start_job("VERIFY", wobj, full=False)
        await self._wait(job, timeout, "VERIFY")
        if job.code is not None:
            raise CommandError(job.code, job.message or ErrorCode(job.code).text)
        return ok("VERIFY", wobj, "PASS" if job.passed else "FAIL", fixed(job.drift_mm, 3),
                  fixed(job.drift_deg, 4))

    async def _wait(self, job: JobView, timeout: float, verb: str) -> None:
        try:
            await asyncio.wait_for(job.done.wait(), timeout)
        except asyncio.TimeoutError:
            # Nobody waits for the result any more: do not leave the robot moving on its own.
            self.backend.abort(f"{verb} timeout after {timeout:g} s")
            raise CommandError(ErrorCode.TIMEOUT,
                               f"no result within {timeout:g} s; aborted") from None

    async def _do_result(self, request: Request) -> str:
        self._arity(request, 1, 1)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        # a file read, however bounded, never on the event loop
        stored = await asyncio.to_thread(self.backend.current_result, wobj)
        if stored is None:
            raise CommandError(ErrorCode.NO_RESULT, f"no result for work object {wobj}")
        return ok("RESULT", wobj, *result_fields(stored.base_T_wobj))

    async def _do_pose(self, request: Request) -> str:
        self._arity(request, 1, 1)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        # a file read, however bounded, never on the event loop
        stored = await asyncio.to_thread(self.backend.current_result, wobj)
        if stored is None:
            raise CommandError(ErrorCode.NO_RESULT, f"no result for work object {wobj}")
        return pose_tuple(stored.base_T_wobj)

    async def _do_quality(self, request: Request) -> str:
        self._arity(request, 1, 1)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        stored = self.backend.current_result(wobj)
        if stored is None:
            raise CommandError(ErrorCode.NO_RESULT, f"no result for work object {wobj}")
        return ok("QUALITY", wobj, *quality_fields(stored))

    async def _do_frame(self, request: Request) -> str:
        self._arity(request, 2, 2)
        wobj = parse_wobj(request.args[0], self.backend.work_object_ids())
        try:
            convention = conventions.parse_convention(request.args[1])
        except ValueError as err:
            raise CommandError(ErrorCode.INVALID_ARGUMENT, str(err)) from err
        stored = self.backend.current_result(wobj)
        if stored is None:
            raise CommandError(ErrorCode.NO_RESULT, f"no result for work object {wobj}")
        return frame_reply(wobj, convention, stored.base_T_wobj)


def quality_fields(stored) -> list[str]:
    """95 % bound mm (3 decimals) and deg (4), rms residual mm (3), number of points, time of
    the run (UTC, ISO 8601), from a stored result's details.

    :raises CommandError: 06 when the result recorded no uncertainty (the paper's method)"""
    d = stored.details
    try:
        values = (float(d["uncertainty_mm"]), float(d["uncertainty_deg"]), float(d["residual_mm"]))
        points = len(d["points_mm"])
    except (KeyError, TypeError, ValueError):
        values, points = (math.nan,), 0
    if not all(math.isfinite(v) for v in values):
        raise CommandError(ErrorCode.NO_RESULT,
                           f"no uncertainty recorded for work object {stored.work_object}")
    return [fixed(values[0], 3), fixed(values[1], 4), fixed(values[2], 3), str(points),
            stored.time_utc]


# --- the listener ----------------------------------------------------------------------------

def peer_allowed(host: str, networks: Iterable) -> bool:
    try:
        addr = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return any(addr.version == net.version and addr in net for net in networks)


class CommandServer:
    """The asyncio TCP listener: several clients, one request at a time per client.

    Bounded by construction: at most ``max_clients`` connections (``max_clients_per_address``
    from one address), each with at most ``write_buffer_bytes`` of unread replies; a client
    that is dropped or evicted is closed at once (its unread replies discarded), and the
    listener keeps accepting when the process runs out of file descriptors.

    :param networks: client networks allowed to connect (others are closed at once, logged)
    :param terminator: bytes appended to every reply
    """

    #: a client that does not read its replies for this long is dropped
    write_timeout_s = 60.0
    #: unread replies buffered per client before the server waits for it to read
    write_buffer_bytes = 64 * 1024
    read_size = 4096

    def __init__(self, processor: CommandProcessor, *, bind: str, port: int,
                 networks: Iterable, terminator: bytes = b"\r\n", max_clients: int = 16,
                 max_clients_per_address: int | None = None):
        self.processor = processor
        self.bind = bind
        self.port = port
        self.networks = tuple(networks)
        self.terminator = terminator
        self.max_clients = max_clients
        self.max_clients_per_address = max_clients_per_address or max_clients
        self._sock: socket.socket | None = None
        self._accepting: asyncio.Task | None = None
        self._spare_fd: int | None = None
        self._last_fd_warning = 0.0
        self._clients: dict[asyncio.Task, _ClientInfo] = {}

    @property
    def listening(self) -> bool:
        return self._accepting is not None and not self._accepting.done()

    @property
    def address(self) -> tuple[str, int]:
        """The bound (address, port); the real port when 0 was asked for."""
        assert self._sock is not None
        return self._sock.getsockname()[:2]

    async def start(self) -> None:
        self._sock = listening_socket(self.bind, self.port)
        self._spare_fd = _open_spare()
        self._accepting = asyncio.create_task(self._accept_loop(), name="accept")

    def stop_listening(self) -> None:
        """Accept no new clients; the connected ones stay."""
        if self._accepting is not None:
            self._accepting.cancel()
        if self._sock is not None and self._sock.fileno() >= 0:
            asyncio.get_running_loop().remove_reader(self._sock.fileno())
            self._sock.close()
        if self._spare_fd is not None:
            os.close(self._spare_fd)
            self._spare_fd = None

    async def close(self) -> None:
        """Stop accepting and drop every client."""
        self.stop_listening()
        for task in list(self._clients):
            task.cancel()
        if self._clients:
            await asyncio.gather(*self._clients, return_exceptions=True)
        if self._accepting is not None:
            await asyncio.gather(self._accepting, return_exceptions=True)

    def reconfigure(self, *, networks: Iterable, terminator: bytes, max_clients: int,
                    max_clients_per_address: int | None = None) -> None:
        """Apply reloadable settings; they count from the next request or connection."""
        self.networks = tuple(networks)
        self.terminator = terminator
        self.max_clients = max_clients
        self.max_clients_per_address = max_clients_per_address or max_clients

    @property
    def client_count(self) -> int:
        return len(self._clients)

    # accepting -------------------------------------------------------------------------------
    async def _accept_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, peername = await loop.sock_accept(self._sock)
            except OSError as err:
                if err.errno not in _OUT_OF_RESOURCES:
                    raise
                self._shed_connection(err)
                await asyncio.sleep(0.05)
                continue
            self._admit(conn, peername)

    def _shed_connection(self, err: OSError) -> None:
        """No descriptor left for a new connection: free the spare one, accept the waiting
        connection and close it at once (the client sees a reset, not a hang), and say so
        at most every 10 s."""
        now = time.monotonic()
        if now - self._last_fd_warning > 10.0:
            self._last_fd_warning = now
            log.error("out of file descriptors (%s, %d clients): refusing new connections",
                      err.strerror or err, len(self._clients))
        if self._spare_fd is not None:
            os.close(self._spare_fd)
            self._spare_fd = None
        try:
            conn, _ = self._sock.accept()
            conn.close()
        except OSError:
            pass
        self._spare_fd = _open_spare()

    def _admit(self, conn: socket.socket, peername) -> None:
        peer = f"{peername[0]}:{peername[1]}"
        host = str(peername[0])
        if not peer_allowed(host, self.networks):
            log.warning("refused client %s: not in the allowed networks", peer)
            conn.close()
            return
        if _peer_gone(conn):  # connected and gone again before we got to it
            conn.close()
            return
        same = [t for t, i in self._clients.items() if i.host == host]
        if len(same) >= self.max_clients_per_address and not self._make_room(peer, same):
            log.warning("refused client %s: %d clients from that address, all busy", peer,
                        len(same))
            conn.close()
            return
        if len(self._clients) >= self.max_clients and not self._make_room(peer, self._clients):
            log.warning("refused client %s: %d clients, all busy", peer, len(self._clients))
            conn.close()
            return
        conn.setblocking(False)
        info = _ClientInfo(peer, host, sock=conn)
        task = asyncio.create_task(self._client(conn, info), name=f"client {peer}")
        self._clients[task] = info

    def _make_room(self, newcomer: str, among: Iterable[asyncio.Task]) -> bool:
        """At a limit, close one client (never one whose request is being answered, e.g.
        waiting in CALW): first one that does not read its replies, then one stalled in the
        middle of a line, then one that never sent a request, and only then the one idle
        longest (a PLC that reconnects must not be locked out by its own dead connection).
        So a few hostile or broken clients cannot disconnect the controller."""
        ranked = []
        for task in among:
            info = self._clients.get(task)
            if info is None:
                continue
            if info.sock is not None and _peer_gone(info.sock):
                info.dead = True  # closed or reset by its peer, not yet noticed: first to go
            elif info.busy:
                continue
            ranked.append((info.eviction_rank(), info.last_active, task, info))
        if not ranked:
            return False
        _, _, task, info = min(ranked, key=lambda item: item[:2])
        log.warning("client limit reached: dropping %s (%s, idle %.0f s) for %s", info.peer,
                    info.describe(), time.monotonic() - info.last_active, newcomer)
        del self._clients[task]
        info.evicted = True
        if info.writer is not None:
            info.writer.transport.abort()
        task.cancel()
        return True

    # one client ------------------------------------------------------------------------------
    async def _client(self, conn: socket.socket, info: _ClientInfo) -> None:
        peer = info.peer
        try:
            reader, writer = await asyncio.open_connection(sock=conn, limit=self.read_size)
        except OSError as err:
            log.info("client %s: connection lost at once (%s)", peer, err)
            conn.close()
            self._clients.pop(asyncio.current_task(), None)
            return
        info.writer = writer
        writer.transport.set_write_buffer_limits(high=self.write_buffer_bytes)
        _set_keepalive(conn)
        # no kernel autotuning up to megabytes of replies a client does not read
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.write_buffer_bytes // 2)
        log.info("client %s connected", peer)
        splitter = LineSplitter()
        clean = True
        try:
            while True:
                data = await reader.read(self.read_size)
                if not data:
                    break
                info.last_active = time.monotonic()
                for item in splitter.feed(data):
                    info.busy = True
                    info.requests += 1
                    reply = await self.processor.handle(item, peer)
                    info.busy = False
                    writer.write(reply.encode("ascii", "replace") + self.terminator)
                    if writer.transport.get_write_buffer_size() > 0:
                        info.blocked_since = time.monotonic()
                        await asyncio.wait_for(writer.drain(), self.write_timeout_s)
                        info.blocked_since = 0.0
                    else:  # fairness: one request, then the other clients' turn
                        await asyncio.sleep(0)
                info.partial = splitter.pending
        except asyncio.TimeoutError:
            log.warning("client %s: dropped, it stopped reading replies", peer)
            clean = False
        except (ConnectionError, OSError) as err:
            log.info("client %s: connection lost (%s)", peer, err)
            clean = False
        except asyncio.CancelledError:
            clean = False
        finally:
            self._clients.pop(asyncio.current_task(), None)
            if clean:
                writer.close()  # flushes what is still buffered, then closes
            else:  # unread replies must not keep the socket (and its descriptor) alive
                writer.transport.abort()
            log.info("client %s disconnected%s", peer, " (evicted)" if info.evicted else "")


_OUT_OF_RESOURCES = {errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM}


def _open_spare() -> int | None:
    """A descriptor kept in reserve, so a connection can be accepted (and closed) even when
    the process has no other descriptor left."""
    try:
        return os.open(os.devnull, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None


def listening_socket(bind: str, port: int, backlog: int = 64) -> socket.socket:
    """A non-blocking listening socket on ``bind``; ``::`` also accepts IPv4 clients (the
    kernel's and asyncio's default there is IPv6 only)."""
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6:
            dual = ipaddress.ip_address(bind.split("%", 1)[0]).is_unspecified
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0 if dual else 1)
        sock.bind((bind, port))
        sock.listen(backlog)
        sock.setblocking(False)
    except BaseException:
        sock.close()
        raise
    return sock


@dataclass
class _ClientInfo:
    peer: str
    host: str = ""
    last_active: float = field(default_factory=time.monotonic)
    busy: bool = False
    requests: int = 0
    partial: bool = False        # the last bytes it sent are not a whole line yet
    blocked_since: float = 0.0   # waiting for it to read its replies since then
    evicted: bool = False
    writer: asyncio.StreamWriter | None = None
    sock: socket.socket | None = None
    dead: bool = False           # its peer has closed or reset the connection

    def eviction_rank(self) -> int:
        if self.dead:
            return -1
        if self.blocked_since:
            return 0
        if self.partial:
            return 1
        if not self.requests:
            return 2
        return 3

    def describe(self) -> str:
        return ("not reading its replies", "stalled mid-line", "no request yet",
                "idle", "closed by its peer")[self.eviction_rank()]


def _peer_gone(sock: socket.socket) -> bool:
    """Whether the peer has closed (EOF with nothing left to read) or reset the connection."""
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True


def _set_keepalive(sock: socket.socket) -> None:
    """TCP keepalive, so a peer that vanished (cable pulled, controller rebooted) is noticed in
    about two minutes instead of the kernel's default two hours."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (("TCP_KEEPIDLE", 60), ("TCP_KEEPINTVL", 15), ("TCP_KEEPCNT", 4)):
        if hasattr(socket, name):
            sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)
