"""A robot whose own program is the motion executor (ABB, KUKA, FANUC, UR, ... with a socket).

The plugin listens on its own TCP port; the robot program connects to it, says which pose
convention it speaks, and then asks, in lock-step, for the next motion: it reports where the
flange is (``NEXT``), and the reply is a target to move to (``MOVE``), ``WAIT``, or the end of
the run (``DONE``/``FAIL``). The exchange, line by line: ``docs/program.md``.

The robot state is the pose the program last reported, stamped when it arrived. A program that
waits for a reply cannot be moving (it is blocked in its socket read), but a reply is never held
longer than ``hold_s``: the program then reports again, so the state is never older than that
and a program that stops asking is noticed within ``request_timeout_s``. Every target has passed
the safety gate (:meth:`wocfd.plugins.Robot.move_linear`) before it is formatted; a move the
gate refuses is never sent.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from wocfd import conventions
from wocfd.clock import Clock
from wocfd.conventions import Convention
from wocfd.errors import (ConnectionLostError, DriverOperationError, DriverTimeoutError,
                          ErrorCode, ProtocolError, RobotFaultError, UnreachableError)
from wocfd.plugins import Robot, RobotFault, RobotState
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.server import LineSplitter, Rejected

log = logging.getLogger(__name__)

#: every line either side sends fits an ABB RAPID string (80 characters)
MAX_REPLY = 79
TERMINATORS = {"CRLF": b"\r\n", "CR": b"\r", "LF": b"\n"}
#: move numbers cycle 1..9; 0 means "no move yet on this connection"
MOVE_NUMBERS = 9
#: the kinds of a UR reply tuple ``(kind,n,v,w,x,y,z,rx,ry,rz)``
UR_KIND = {"WAIT": 0, "MOVE": 1, "DONE": 2, "FAIL": 3, "ER": 4}
_NUMBER = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]{1,3})?")
_SEPARATORS = re.compile(r"[,\s\[\]()]+")


class _Refused(Exception):
    """A request the plugin answers with ``ER`` (and keeps the connection)."""

    def __init__(self, verb: str, code: ErrorCode, text: str):
        self.verb, self.code, self.text = verb, code, text
        super().__init__(f"{verb}: {code} {text}")


@dataclass
class _Session:
    """One connection of a robot program."""

    sock: socket.socket
    peer: str
    convention: Convention | None = None
    pose: np.ndarray | None = None    # base_T_flange last reported (mm)
    stamp: float = 0.0                # clock time it arrived
    waiting: bool = False             # the program is blocked in a NEXT, waiting for the reply
    sent_move: int = 0                # number of the last MOVE sent (0: none yet)
    in_motion: bool = False           # a MOVE was sent and not yet reported as done
    fault: str = ""                   # the program reported FAULT
    refused: int = 0                  # number of the last MOVE the program could not reach
    closed: bool = False


@dataclass
class _Move:
    number: int
    fields: list[str]                 # speeds and pose, already in the session's convention
    target: np.ndarray
    session: _Session | None = None  # the connection it is meant for
    taken: bool = False
    withdrawn: bool = False


class ProgramRobot(Robot):
    """A robot moved by its own controller program over a socket (``docs/program.md``).

    :param port: TCP port the robot program connects to
    :param bind: address to listen on (loopback by default; the cell network's for a robot)
    :param terminator: line end of every reply: ``CRLF``, ``CR`` (FANUC KAREL) or ``LF``
    :param hold_s: longest a ``NEXT`` waits for a motion before it is answered ``WAIT``
        (keep it below ``safety.max_state_age_s``: the reported pose is that old at most)
    :param request_timeout_s: longest the program may take to send its next request after a
        reply other than ``MOVE``; then the connection counts as lost
    :param move_timeout_s: longest a move may take, from ``MOVE`` to the program's report
    """

    reconnect_on_loss = False  # the program dials in; the listening socket stays open for it

    def __init__(self, *, port: int = 5021, bind: str = "127.0.0.1", terminator: str = "CRLF",
                 hold_s: float = 0.2, request_timeout_s: float = 5.0,
                 move_timeout_s: float = 60.0, clock: Clock | None = None,
                 limits: SafetyLimits | None = None, settle_s: float = 0.0):
        super().__init__(clock=clock, limits=limits, settle_s=settle_s)
        if terminator.upper() not in TERMINATORS:
            raise ValueError(f"terminator must be one of {', '.join(TERMINATORS)}")
        if not 0 <= port <= 65535:
            raise ValueError("port must be 0..65535")
        for name, value in (("hold_s", hold_s), ("request_timeout_s", request_timeout_s),
                            ("move_timeout_s", move_timeout_s)):
            if not value > 0.0:
                raise ValueError(f"{name} must be positive")
        if hold_s >= self.gate.limits.max_state_age_s:
            raise ValueError(f"hold_s ({hold_s} s) must be below safety.max_state_age_s "
                             f"({self.gate.limits.max_state_age_s} s)")
        if request_timeout_s <= hold_s:
            raise ValueError("request_timeout_s must be longer than hold_s")
        self.port, self.bind = int(port), bind
        self.terminator = TERMINATORS[terminator.upper()]
        self.hold_s = float(hold_s)
        self.request_timeout_s = float(request_timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self._cv = threading.Condition()
        self._listener: socket.socket | None = None
        self._session: _Session | None = None
        self._move: _Move | None = None
        self._outcome: tuple[str, int, str, str] | None = None   # (kind, wobj, code, text)
        self._last_pose: np.ndarray | None = None
        self._last_stamp = 0.0
        self._next_number = 0
        self._threads: list[threading.Thread] = []

    @property
    def address(self) -> tuple[str, int]:
        """The listening (address, port): the real port when 0 was asked for."""
        assert self._listener is not None
        return self._listener.getsockname()[:2]

    # --- lifecycle -------------------------------------------------------------------------
    def _connect(self) -> None:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.bind, self.port))
            listener.listen(2)
        except OSError as err:
            listener.close()
            raise ConnectionLostError(f"cannot listen for the robot program on "
                                      f"{self.bind}:{self.port}: {err}") from err
        listener.settimeout(0.2)
        self._listener = listener
        self._start_thread(self._accept_loop, "program-accept")
        log.info("waiting for the robot program on %s:%d", *self.address)

    def _close(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        with self._cv:
            session = self._session
            self._session = None
            self._cv.notify_all()
        if session is not None:
            self._drop(session, "closing")
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._threads = [t for t in self._threads if t.is_alive()]

    def _start_thread(self, target, name: str, *args) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads = [t for t in self._threads if t.is_alive()] + [thread]
        thread.start()

    # --- the Robot hooks -------------------------------------------------------------------
    def _read_state(self) -> RobotState:
        deadline = time.monotonic() + self.request_timeout_s
        with self._cv:
            while True:
                s = self._session
                if s is None or s.convention is None or s.fault:
                    pose = self._last_pose if self._last_pose is not None else np.eye(4)
                    if s is not None and s.fault:
                        return RobotState(pose.copy(), self._last_stamp,
                                          fault=RobotFault.CONTROLLER_ERROR,
                                          detail=f"robot program: {s.fault}")
                    return RobotState(pose.copy(), self._last_stamp,
                                      fault=RobotFault.CONNECTION_LOST,
                                      detail=f"no robot program on port {self.port}")
                if s.in_motion:
                    return RobotState(s.pose.copy(), s.stamp, moving=True)
                if s.waiting and s.pose is not None:
                    return RobotState(s.pose.copy(), s.stamp)
                # between a reply and the program's next report: it is on its way
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    return RobotState(
                        (s.pose if s.pose is not None else np.eye(4)).copy(), s.stamp,
                        fault=RobotFault.CONNECTION_LOST,
                        detail=f"robot program silent for {self.request_timeout_s:g} s")
                self._cv.wait(remaining)

    def _move_linear(self, base_T_flange: np.ndarray, speed: MotionSpeed) -> None:
        with self._cv:
            s = self._require_session()
            self._next_number = self._next_number % MOVE_NUMBERS + 1
            try:
                fields = (conventions.format_speed(s.convention, speed) +
                          conventions.format_pose(s.convention, base_T_flange))
            except ValueError as err:
                raise ProtocolError(f"cannot send the move: {err}") from err
            move = _Move(self._next_number, fields, base_T_flange, s)
            line = self._format_move(s.convention, move)
            if len(line) > MAX_REPLY:
                raise ProtocolError(f"MOVE line of {len(line)} characters exceeds {MAX_REPLY}")
            self._move = move
            self._cv.notify_all()
            # 1. the program comes to ask (it is held in NEXT or on its way)
            self._wait_for(lambda: move.taken or move.withdrawn or s.closed or s.fault,
                           self.request_timeout_s, s, "to ask for the move")
            if move.withdrawn:
                raise DriverOperationError("stopped before the robot program received the move")
            # 2. the program moves and reports the pose it reached
            self._wait_for(lambda: not s.in_motion or s.closed or s.fault,
                           self.move_timeout_s, s, f"to report the end of move {move.number}")
            if s.refused == move.number:
                s.refused = 0
                raise UnreachableError(f"the robot program cannot reach move {move.number} "
                                       f"{np.round(base_T_flange[:3, 3], 1).tolist()} mm")

    def _wait_for(self, done, timeout_s: float, s: _Session, what: str) -> None:
        """Wait (holding the condition) until ``done()``; raise when the session failed."""
        deadline = time.monotonic() + timeout_s
        while not done():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                if self._move is not None and not self._move.taken:
                    self._move = None
                self._drop(s, f"no report within {timeout_s:g} s")   # the condition is an RLock
                raise DriverTimeoutError(f"the robot program took more than {timeout_s:g} s "
                                         f"{what}")
            self._cv.wait(remaining)
        if self._move is not None and not self._move.taken and (s.closed or s.fault):
            self._move = None
        if s.fault:
            raise RobotFaultError(f"robot program reported a fault: {s.fault}")
        if s.closed:
            raise ConnectionLostError("the robot program's connection was lost")

    def _require_session(self) -> _Session:
        s = self._session
        if s is None or s.convention is None:
            raise ConnectionLostError(f"no robot program connected on port {self.port}")
        return s

    def _stop(self) -> None:
        """A move not yet handed to the program is withdrawn; a move the program has received
        runs to its end (a robot program cannot be interrupted from outside; it is at most one
        step of the safety gate)."""
        with self._cv:
            if self._move is not None and not self._move.taken:
                self._move.withdrawn = True
                self._move = None
                self._cv.notify_all()

    # --- the device worker's hook ----------------------------------------------------------
    def run_finished(self, wobj: int, code: str | None, message: str = "") -> None:
        """A calibration ended: the program's next ``NEXT`` is answered ``DONE`` or ``FAIL``."""
        with self._cv:
            if code is None:
                self._outcome = ("DONE", wobj, "", "")
            else:
                self._outcome = ("FAIL", wobj, code, message)
            self._cv.notify_all()

    # --- the connection --------------------------------------------------------------------
    def _accept_loop(self) -> None:
        listener = self._listener
        while listener is not None and self._listener is listener:
            try:
                sock, addr = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            session = _Session(sock, f"{addr[0]}:{addr[1]}")
            with self._cv:
                old, self._session = self._session, session
                self._cv.notify_all()
            if old is not None:
                log.warning("robot program %s replaces %s", session.peer, old.peer)
                self._drop(old, "replaced by a new connection")
            log.info("robot program connected from %s", session.peer)
            self._start_thread(self._serve, f"program-{session.peer}", session)

    def _drop(self, s: _Session, why: str) -> None:
        with self._cv:
            if s.closed:
                return
            s.closed = True
            s.waiting = False
            if self._session is s:
                self._session = None
            self._cv.notify_all()
        log.warning("robot program %s: connection closed (%s)", s.peer, why)
        try:
            s.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.sock.close()

    def _serve(self, s: _Session) -> None:
        splitter = LineSplitter()
        timeout = self.request_timeout_s
        deadline = time.monotonic() + timeout
        s.sock.settimeout(0.2)
        try:
            while not s.closed:
                try:
                    data = s.sock.recv(4096)
                except TimeoutError:
                    if time.monotonic() > deadline:
                        self._drop(s, f"silent for {timeout:g} s")
                        return
                    continue
                if not data:
                    self._drop(s, "closed by the robot program")
                    return
                for item in splitter.feed(data):
                    reply, moving = self._handle(s, item)
                    if s.closed:
                        return
                    s.sock.sendall(reply.encode("ascii") + self.terminator)
                    # after a MOVE the waiting move times out first (and drops the session)
                    timeout = (self.move_timeout_s + self.request_timeout_s if moving
                               else self.request_timeout_s)
                    deadline = time.monotonic() + timeout
        except OSError as err:
            self._drop(s, str(err))

    def _handle(self, s: _Session, item: bytes | Rejected) -> tuple[str, bool]:
        """One request -> (reply line, whether it handed out a move)."""
        if isinstance(item, Rejected):
            log.warning("robot program %s: rejected input (%s)", s.peer, item.reason)
            return self._refusal(s, _Refused("?", ErrorCode.BAD_LINE, item.reason)), False
        text = item.decode("ascii")
        tokens = [t for t in _SEPARATORS.split(text.strip()) if t]
        # URScript prints a pose as p[x, y, z, rx, ry, rz]: its "p" is not a field
        tokens = tokens[:1] + [t for t in tokens[1:] if t not in ("p", "P")]
        verb = tokens[0].upper() if tokens else "?"
        log.debug("robot program %s: %s", s.peer, text)
        try:
            if verb == "HELLO":
                return self._hello(s, tokens[1:]), False
            if verb in ("NEXT", "REFUSE"):
                return self._next(s, tokens[1:], verb)
            if verb == "FAULT":
                with self._cv:
                    s.fault = " ".join(tokens[1:])[:60] or "unspecified"
                    self._cv.notify_all()
                log.error("robot program %s reports a fault: %s", s.peer, s.fault)
                return "OK,FAULT", False
            raise _Refused(verb if verb.isalnum() and len(verb) <= 8 else "?",
                           ErrorCode.UNKNOWN_COMMAND,
                           "unknown request; HELLO, NEXT, REFUSE or FAULT")
        except _Refused as refusal:
            log.warning("robot program %s: refused %r: %s", s.peer, text[:64], refusal.text)
            return self._refusal(s, refusal), False

    def _refusal(self, s: _Session, r: _Refused) -> str:
        if s.convention is Convention.UR and r.verb in ("NEXT", "REFUSE"):
            return _ur_tuple("ER", r.code)
        return ",".join(["ER", r.verb, r.code, r.text.replace(",", ";")])[:MAX_REPLY]

    def _hello(self, s: _Session, args: list[str]) -> str:
        if len(args) != 1:
            raise _Refused("HELLO", ErrorCode.WRONG_ARGUMENT_COUNT, "HELLO,<convention>")
        try:
            convention = conventions.parse_convention(args[0])
        except ValueError as err:
            raise _Refused("HELLO", ErrorCode.INVALID_ARGUMENT, str(err)) from err
        with self._cv:
            s.convention = convention
            s.sent_move, s.in_motion, s.fault = 0, False, ""
            self._outcome = None   # a result of an earlier run is not this program's
        log.info("robot program %s speaks %s", s.peer, convention.value)
        return f"OK,HELLO,{convention.value}"

    def _next(self, s: _Session, args: list[str], verb: str) -> tuple[str, bool]:
        """``NEXT,<n>,<pose>``: move n done (0: none yet), here is the flange; ``REFUSE`` the
        same, but move n was out of the robot's reach and not run."""
        conv = s.convention
        if conv is None:
            raise _Refused(verb, ErrorCode.NOT_READY, "send HELLO,<convention> first")
        count = conventions.COUNTS[conv]
        if len(args) != 1 + count:
            raise _Refused(verb, ErrorCode.WRONG_ARGUMENT_COUNT,
                           f"takes n and {count} numbers: {' '.join(conventions.FIELDS[conv])}")
        if not all(_NUMBER.fullmatch(a) for a in args):
            raise _Refused(verb, ErrorCode.INVALID_ARGUMENT, "fields must be numbers")
        number = float(args[0])     # a robot language may print 3 as 3.0 (URScript)
        if number != int(number) or number < 0:
            raise _Refused(verb, ErrorCode.INVALID_ARGUMENT,
                           "the move number must be a whole number")
        number = int(number)
        try:
            pose = conventions.from_values(conv, [float(a) for a in args[1:]])
        except ValueError as err:
            raise _Refused(verb, ErrorCode.INVALID_ARGUMENT, str(err)) from err
        with self._cv:
            if number != s.sent_move:
                raise _Refused(verb, ErrorCode.INVALID_ARGUMENT,
                               f"expected the number of the last MOVE, {s.sent_move}")
            if verb == "REFUSE":
                if not s.in_motion:
                    raise _Refused(verb, ErrorCode.INVALID_ARGUMENT, "no MOVE to refuse")
                s.refused = number
                log.info("robot program %s: move %d out of reach", s.peer, number)
            s.pose, s.stamp = pose, self.clock.now()
            self._last_pose, self._last_stamp = pose, s.stamp
            s.in_motion, s.waiting = False, True
            self._cv.notify_all()
            deadline = time.monotonic() + self.hold_s
            try:
                while not s.closed:
                    if self._outcome is not None:
                        kind, wobj, code, message = self._outcome
                        self._outcome = None
                        return self._format_outcome(conv, kind, wobj, code, message), False
                    move = self._move
                    if move is not None and move.session is s:
                        self._move = None
                        move.taken = True
                        s.sent_move, s.in_motion = move.number, True
                        self._cv.notify_all()
                        return self._format_move(conv, move), True
                    remaining = deadline - time.monotonic()
                    if remaining <= 0.0:
                        return (_ur_tuple("WAIT") if conv is Convention.UR else "WAIT"), False
                    self._cv.wait(remaining)
                return "", False
            finally:
                s.waiting = False

    # --- formatting ------------------------------------------------------------------------
    @staticmethod
    def _format_move(conv: Convention, move: _Move) -> str:
        if conv is Convention.UR:
            return "(" + ",".join([str(UR_KIND["MOVE"]), str(move.number), *move.fields]) + ")"
        return ",".join(["MOVE", str(move.number), *move.fields])

    @staticmethod
    def _format_outcome(conv: Convention, kind: str, wobj: int, code: str, message: str) -> str:
        if conv is Convention.UR:
            return _ur_tuple(kind, wobj if kind == "DONE" else int(code))
        if kind == "DONE":
            return f"DONE,{wobj}"
        return ",".join(["FAIL", code, message.replace(",", ";")])[:MAX_REPLY]


def _ur_tuple(kind: str, value: int | str = 0) -> str:
    """A reply URScript reads with ``socket_read_ascii_float(10)``: kind, one integer, zeros."""
    return "(" + ",".join([str(UR_KIND[kind]), str(int(value))] + ["0"] * 8) + ")"

