"""The ``program`` robot plugin against a scripted robot program (docs/program.md), in-process."""

import math
import socket
import threading
import time

import numpy as np
import pytest

from urscript import socket_read_ascii_float
from wocfd import geometry
from wocfd.conventions import Convention, format_pose, from_values
from wocfd.drivers.program import ProgramRobot
from wocfd.errors import (ConnectionLostError, DriverOperationError, DriverTimeoutError,
                          LimitViolation, RobotFaultError)
from wocfd.plugins import RobotFault
from wocfd.safety import SafetyLimits

START = geometry.make_transform(geometry.rot_x(math.pi), [450.0, 0.0, 400.0])


class Program:
    """A robot program's socket: one line out, one line in."""

    def __init__(self, address, convention="ABB"):
        self.sock = socket.create_connection(address, timeout=5.0)
        self.buf = b""
        self.convention = Convention(convention)
        self.pose = START.copy()
        self.done = 0
        self.seen: list[str] = []

    def ask(self, line: str) -> str:
        self.sock.sendall(line.encode() + b"\r\n")
        while b"\r\n" not in self.buf:
            data = self.sock.recv(4096)
            if not data:
                raise ConnectionError("closed")
            self.buf += data
        reply, self.buf = self.buf.split(b"\r\n", 1)
        self.seen.append(reply.decode())
        return reply.decode()

    def next(self) -> str:
        return self.ask(",".join(["NEXT", str(self.done),
                                  *format_pose(self.convention, self.pose)]))

    def close(self):
        self.sock.close()


def obey(program: Program, stop: threading.Event, offset_mm=(0.0, 0.0, 0.0),
         vanish_after: int | None = None):
    """The program's loop: report, and move where told (landing ``offset_mm`` off)."""
    moves = 0
    while not stop.is_set():
        try:
            reply = program.next()
        except OSError:
            return
        fields = reply.split(",")
        if fields[0] == "MOVE":
            if vanish_after is not None and moves >= vanish_after:
                return
            program.pose = from_values(program.convention, [float(f) for f in fields[4:]])
            program.pose[:3, 3] += offset_mm
            program.done = int(fields[1])
            moves += 1
        elif fields[0] in ("DONE", "FAIL"):
            return


@pytest.fixture
def robot():
    r = ProgramRobot(port=0, hold_s=0.05, request_timeout_s=1.0, move_timeout_s=2.0,
                     limits=SafetyLimits(envelope_min_mm=(0, -500, 0),
                                         envelope_max_mm=(800, 500, 800)))
    r.connect()
    yield r
    r.close()


@pytest.fixture
def program(robot):
    programs = []
    threads = []
    stop = threading.Event()

    def start(convention="ABB", **kw):
        p = Program(robot.address, convention)
        assert p.ask(f"HELLO,{convention}") == f"OK,HELLO,{convention}"
        programs.append(p)
        t = threading.Thread(target=obey, args=(p, stop), kwargs=kw, daemon=True)
        threads.append(t)
        t.start()
        return p

    yield start
    stop.set()
    for p in programs:
        p.close()
    for t in threads:
        t.join(5.0)


def wait_until(predicate, timeout=3.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_without_a_program_the_robot_is_not_ready(robot):
    state = robot.state()
    assert state.fault is RobotFault.CONNECTION_LOST
    assert "no robot program" in state.detail
    with pytest.raises(RobotFaultError):
        robot.flange_pose()


@pytest.mark.parametrize("convention", ["ABB", "KUKA", "FANUC", "RPY"])
def test_a_move_uses_the_pose_the_program_reports(robot, program, convention):
    p = program(convention, offset_mm=(0.3, -0.2, 0.1))
    assert np.allclose(robot.flange_pose(), START, atol=1e-3)
    target = START.copy()
    target[:3, 3] += [10.0, -5.0, 2.0]
    reached = robot.move_linear(target)
    assert np.allclose(reached[:3, 3], target[:3, 3] + [0.3, -0.2, 0.1], atol=1e-3)
    assert np.allclose(robot.flange_pose()[:3, 3], reached[:3, 3], atol=1e-3)
    moves = [line for line in p.seen if line.startswith("MOVE")]
    assert len(moves) == 1 and moves[0].startswith("MOVE,1,250,60,")
    assert all(len(line) <= 79 for line in p.seen)


def test_ur_programs_get_tuples_in_metres(robot, program):
    p = Program(robot.address, "UR")
    try:
        assert p.ask("HELLO,ur") == "OK,HELLO,UR"
        assert p.next() == "(0,0,0,0,0,0,0,0,0,0)"   # WAIT
        # URScript's get_actual_tcp_pose() printed with to_str: p[...]
        x, y, z, rx, ry, rz = format_pose(Convention.UR, START)
        assert p.ask(f"NEXT,0,p[{x}, {y}, {z}, {rx}, {ry}, {rz}]").startswith("(0,")
        result = {}
        mover = threading.Thread(target=lambda: result.setdefault(
            "error", _try(robot.move_linear, START @ geometry.make_transform(
                translation=[0, 0, -5.0]))))
        mover.start()
        reply = ""
        while not reply.startswith("(1,"):
            reply = p.next()
        r, rest = socket_read_ascii_float(reply.encode() + b"\n", 10)   # as URScript reads it
        assert r[0] == 10 and r[1:5] == [1.0, 1.0, 0.25, 1.047] and not rest.strip()
        fields = reply.strip("()").split(",")
        p.pose = from_values(Convention.UR, [float(f) for f in fields[4:]])
        p.done = 1
        p.next()
        mover.join(5.0)
        assert result["error"] is None
        assert p.ask("NEXT,7,1,2,3,0,0,0") == "(4,3,0,0,0,0,0,0,0,0)"   # wrong move number
        assert p.ask("NEXT,1.0,p[0.45,0,0.395,3.14159,0,0]").startswith("(0,")   # 1.0 is 1
    finally:
        p.close()


def _try(fn, *args):
    try:
        fn(*args)
    except Exception as err:  # noqa: BLE001 (handed back to the test thread)
        return err
    return None


def test_the_safety_gate_refuses_before_the_program_sees_the_target(robot, program):
    p = program("KUKA")
    robot.flange_pose()
    outside = START.copy()
    outside[0, 3] = 900.0                     # beyond envelope_max x = 800
    with pytest.raises(LimitViolation, match="envelope"):
        robot.move_linear(outside)
    time.sleep(0.2)                            # a few more NEXT/WAIT rounds
    assert len(p.seen) > 2 and all(line == "WAIT" for line in p.seen[1:]), p.seen


def test_the_end_of_the_run_reaches_the_program(robot, program):
    p = program("FANUC")
    robot.flange_pose()
    robot.run_finished(1, None)
    wait_until(lambda: p.seen and p.seen[-1] == "DONE,1")
    p2 = program("FANUC")                      # a new program replaces the old connection
    robot.flange_pose()
    robot.run_finished(3, "12", "aborted: ABORT command")
    wait_until(lambda: p2.seen and p2.seen[-1] == "FAIL,12,aborted: ABORT command")


def test_a_program_that_stops_asking_is_a_lost_connection(robot, program):
    program("ABB", vanish_after=0)             # takes the MOVE, never reports
    robot.flange_pose()
    target = START.copy()
    target[2, 3] -= 5.0
    with pytest.raises(DriverTimeoutError, match="report the end of move"):
        robot.move_linear(target)
    assert robot.state().fault is RobotFault.CONNECTION_LOST


def test_a_closed_connection_fails_the_move_at_once(robot):
    p = Program(robot.address, "RPY")
    assert p.ask("HELLO,RPY") == "OK,HELLO,RPY"
    p.next()
    target = START.copy()
    target[2, 3] -= 5.0
    result = {}
    mover = threading.Thread(target=lambda: result.setdefault(
        "error", _try(robot.move_linear, target)))
    mover.start()
    while not p.next().startswith("MOVE"):
        pass
    t0 = time.monotonic()
    p.close()
    mover.join(5.0)
    assert isinstance(result["error"], ConnectionLostError)
    assert time.monotonic() - t0 < 1.0


def test_stop_withdraws_a_move_the_program_has_not_received(robot):
    p = Program(robot.address, "ABB")
    assert p.ask("HELLO,ABB") == "OK,HELLO,ABB"
    p.next()                                   # one report, then the program is "busy"
    target = START.copy()
    target[2, 3] -= 5.0
    result = {}
    # the hook alone: a move the gate passed, waiting for the program to come and ask
    mover = threading.Thread(target=lambda: result.setdefault(
        "error", _try(robot._move_linear, target, robot.gate.limits.default_speed)))
    mover.start()
    time.sleep(0.3)
    robot.stop()
    mover.join(5.0)
    assert isinstance(result["error"], DriverOperationError)
    assert "stopped before" in str(result["error"])
    assert p.next() == "WAIT"                  # the withdrawn move is never handed out
    p.close()


def test_bad_requests_get_clear_refusals_and_keep_the_link(robot):
    p = Program(robot.address, "ABB")
    try:
        assert p.ask("NEXT,0,1,2,3,1,0,0,0").startswith("ER,NEXT,05,send HELLO")
        assert p.ask("HELLO,YASKAWA").startswith("ER,HELLO,03,unknown convention")
        assert p.ask("HELLO,ABB") == "OK,HELLO,ABB"
        assert p.ask("NEXT,0,1,2,3") == "ER,NEXT,02,takes n and 7 numbers: x y z q1 q2 q3 q4"
        assert p.ask("NEXT,0,1,2,3,0.5,0.5,0,0").startswith("ER,NEXT,03,quaternion norm")
        assert p.ask("NEXT,0,1,2,x,1,0,0,0") == "ER,NEXT,03,fields must be numbers"
        assert p.ask("JUMP").startswith("ER,JUMP,01")
        assert p.ask("FAULT,joint 3 limit") == "OK,FAULT"
        state = robot.state()
        assert state.fault is RobotFault.CONTROLLER_ERROR and "joint 3 limit" in state.detail
        assert p.ask("HELLO,ABB") == "OK,HELLO,ABB"   # a HELLO starts afresh
        assert p.next() == "WAIT"
    finally:
        p.close()


def test_options_are_checked():
    with pytest.raises(ValueError, match="max_state_age_s"):
        ProgramRobot(hold_s=0.6)
    with pytest.raises(ValueError, match="terminator"):
        ProgramRobot(terminator="NUL")


@pytest.mark.parametrize("convention", list(Convention))
def test_the_longest_move_line_fits_79_characters(convention):
    from wocfd.conventions import format_pose, format_speed
    from wocfd.drivers.program import _Move
    from wocfd.safety import MotionSpeed

    worst = geometry.make_transform(geometry.axis_angle_to_matrix([-1, -2, -3], 2.0),
                                    [-9999.999, -9999.999, -9999.999])
    fields = format_speed(convention, MotionSpeed(999.0, math.radians(999.0))) + \
        format_pose(convention, worst)
    line = ProgramRobot._format_move(convention, _Move(9, fields, worst))
    assert len(line) <= 79, line


def test_refuse_is_an_unreachable_target_and_keeps_the_link(robot):
    from wocfd.errors import UnreachableError

    p = Program(robot.address, "KUKA")
    assert p.ask("HELLO,KUKA") == "OK,HELLO,KUKA"
    p.next()
    target = START.copy()
    target[0, 3] += 50.0
    result = {}
    mover = threading.Thread(target=lambda: result.setdefault(
        "error", _try(robot.move_linear, target)))
    mover.start()
    reply = p.next()
    while not reply.startswith("MOVE"):
        reply = p.next()
    number = reply.split(",")[1]
    p.done = int(number)                                           # echoed from now on
    # not run: the flange is where it was
    assert p.ask(",".join(["REFUSE", number, *format_pose(Convention.KUKA, p.pose)])) == "WAIT"
    mover.join(5.0)
    assert isinstance(result["error"], UnreachableError)
    asking = threading.Thread(target=p.next)                       # the program goes on
    asking.start()
    assert np.allclose(robot.flange_pose(), START, atol=1e-3)      # still connected, fresh
    asking.join(5.0)
    assert p.ask(",".join(["REFUSE", number, *format_pose(Convention.KUKA, p.pose)])) \
        == "ER,REFUSE,03,no MOVE to refuse"
    p.close()
