"""A simulated robot program: plays the controller program of ``docs/program.md`` against
``wocfd serve``, moving a simulated robot, in one of the pose conventions.

One process holds a scene's world, serves its camera view as an MJPEG stream (the daemon's
``stream`` camera reads it) and runs what an ABB, KUKA, FANUC or UR program would run: connect
to the robot-program port, ``HELLO``, start the calibration with ``CAL`` on the command port,
then ``NEXT`` / ``MOVE`` / ``WAIT`` until ``DONE`` or ``FAIL``, and read the frame with
``FRAME``::

    python -m wocfd.sim.robot_program --convention KUKA --scene paper-table2 \\
        --command 127.0.0.1:5020 --program 127.0.0.1:5021 --stream-port 8080

Written from ``docs/program.md`` alone, with its own small convention formulas (so that a
misunderstanding on either side shows as a wrong frame); it never imports the driver.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from wocfd import geometry
from wocfd.errors import UnreachableError
from wocfd.safety import MotionSpeed

CONVENTIONS = ("UR", "ABB", "KUKA", "FANUC", "RPY")
_T0 = time.monotonic()


# --- the conventions, from docs/program.md -----------------------------------------------------

def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _zyx_angles(r):
    """(z, y, x) angles in radians with r = Rz(z) Ry(y) Rx(x)."""
    y = math.atan2(-r[2, 0], math.hypot(r[2, 1], r[2, 2]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-10:
        return math.atan2(-r[0, 1], r[1, 1]), y, 0.0
    return math.atan2(r[1, 0], r[0, 0]), y, math.atan2(r[2, 1], r[2, 2])


def pose_to_text(conv: str, base_T_flange: np.ndarray) -> list[str]:
    """What this program reports, in its convention and with the documented decimals."""
    xyz = base_T_flange[:3, 3]
    r = base_T_flange[:3, :3]
    if conv == "UR":
        rv = geometry.matrix_to_rotvec(r)
        return [f"{v:.6f}" for v in (*(xyz / 1000.0), *rv)]
    if conv == "ABB":
        rv = geometry.matrix_to_rotvec(r)          # axis * angle -> (cos a/2, sin a/2 axis)
        angle = float(np.linalg.norm(rv))
        axis = rv / angle if angle > 0 else np.zeros(3)
        q = np.array([math.cos(angle / 2), *(math.sin(angle / 2) * axis)])
        if q[0] < 0:
            q = -q
        return [f"{v:.3f}" for v in xyz] + [f"{v:.5f}" for v in q]
    z, y, x = (math.degrees(a) for a in _zyx_angles(r))
    angles = (z, y, x) if conv == "KUKA" else (x, y, z)   # KUKA A,B,C; FANUC W,P,R; RPY
    return [f"{v:.3f}" for v in xyz] + [f"{v:.4f}" for v in angles]


def text_to_pose(conv: str, numbers: list[float]) -> np.ndarray:
    x, y, z, *rot = numbers
    if conv == "UR":
        return geometry.make_transform(geometry.rotvec_to_matrix(rot),
                                       np.array([x, y, z]) * 1000.0)
    if conv == "ABB":
        w, v = rot[0], np.array(rot[1:])
        angle = 2.0 * math.atan2(np.linalg.norm(v), w)
        r = np.eye(3) if np.linalg.norm(v) == 0 else geometry.axis_angle_to_matrix(v, angle)
        return geometry.make_transform(r, np.array([x, y, z]))
    a, b, c = (math.radians(v) for v in rot)
    # KUKA A,B,C: Rz(A) Ry(B) Rx(C); FANUC W,P,R and RPY roll,pitch,yaw: Rz(R) Ry(P) Rx(W)
    r = _rz(a) @ _ry(b) @ _rx(c) if conv == "KUKA" else _rz(c) @ _ry(b) @ _rx(a)
    return geometry.make_transform(r, np.array([x, y, z]))


# --- the program -------------------------------------------------------------------------------

class Line:
    """A line-based TCP client, as a robot program's socket: send one line, read one reply."""

    def __init__(self, host: str, port: int, transcript: list[str] | None, name: str,
                 timeout_s: float = 30.0, connect_within_s: float = 30.0):
        deadline = time.monotonic() + connect_within_s
        while True:
            try:
                self.sock = socket.create_connection((host, port), timeout=2.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.sock.settimeout(timeout_s)
        self.buffer = b""
        self.transcript = transcript
        self.name = name

    def ask(self, line: str) -> str:
        if len(line) > 79:
            raise ValueError(f"request longer than 79 characters: {line}")
        self._log(f"{self.name} > {line}")
        self.sock.sendall(line.encode("ascii") + b"\r\n")
        while b"\n" not in self.buffer and b"\r" not in self.buffer:
            data = self.sock.recv(4096)
            if not data:
                raise ConnectionError(f"{self.name}: connection closed")
            self.buffer += data
        end = min(i for i in (self.buffer.find(b"\r"), self.buffer.find(b"\n")) if i >= 0)
        reply = self.buffer[:end].decode("ascii")
        self.buffer = self.buffer[end + 1:].lstrip(b"\r\n")
        if len(reply) > 79:
            raise ValueError(f"reply longer than 79 characters: {reply}")
        self._log(f"{self.name} < {reply}")
        return reply

    def _log(self, text: str) -> None:
        if self.transcript is not None:
            self.transcript.append(f"{time.monotonic() - _T0:8.3f} {text}")

    def close(self) -> None:
        self.sock.close()


@dataclass
class Outcome:
    ok: bool
    message: str
    moves: int = 0
    frame: list[float] = field(default_factory=list)


def parse_next_reply(conv: str, reply: str) -> tuple[str, list[str]]:
    """(kind, fields) of a NEXT reply: WAIT, MOVE, DONE, FAIL or ER."""
    if conv == "UR" and reply.startswith("("):
        numbers = reply.strip("()").split(",")
        kind = {0: "WAIT", 1: "MOVE", 2: "DONE", 3: "FAIL", 4: "ER"}[int(float(numbers[0]))]
        return kind, numbers[1:]
    fields = reply.split(",")
    return fields[0], fields[1:]


def run_program(world, conv: str, command: tuple[str, int], program: tuple[str, int],
                wobj: int, *, time_scale: float = 1.0, transcript: list[str] | None = None,
                vanish_after: int | None = None, cal_within_s: float = 30.0,
                full: bool = False) -> Outcome:
    """Play the robot program once: a whole calibration of ``wobj``, then FRAME."""
    motion_port = Line(*program, transcript, "program")
    try:
        reply = motion_port.ask(f"HELLO,{conv}")
        if reply != f"OK,HELLO,{conv}":
            return Outcome(False, f"HELLO refused: {reply}")
        cmd = Line(*command, transcript, "command")
        try:
            deadline = time.monotonic() + cal_within_s
            started = False
            done = 0
            moves = 0
            last_try = -math.inf
            report = "NEXT"
            while True:
                pose = world.reported_pose()
                reply = motion_port.ask(",".join([report, str(done), *pose_to_text(conv, pose)]))
                report = "NEXT"
                kind, fields = parse_next_reply(conv, reply)
                if kind == "WAIT":
                    # wocfd has this program's pose now: start the run (once a second while
                    # the daemon still says not ready, 05, as it does until it has seen the
                    # pose, or busy, 04, while it wraps up a run that just ended)
                    if not started and time.monotonic() - last_try >= 1.0:
                        last_try = time.monotonic()
                        answer = cmd.ask(f"CAL,{wobj}" + (",FULL" if full else ""))
                        started = answer.startswith("OK")
                        if not started and (answer[:9] not in ("ER,CAL,05", "ER,CAL,04") or
                                            time.monotonic() > deadline):
                            return Outcome(False, f"CAL refused: {answer}")
                    continue
                if kind == "DONE":
                    break
                if kind in ("FAIL", "ER"):
                    return Outcome(False, reply, moves)
                if vanish_after is not None and moves >= vanish_after:
                    time.sleep(30.0)       # the program stops asking, the socket stays open
                    return Outcome(False, "vanished", moves)
                number, v, w, *target_text = fields
                scale = (1000.0, 1.0) if conv == "UR" else (1.0, math.pi / 180.0)
                speed = MotionSpeed(float(v) * scale[0], float(w) * scale[1])
                target = text_to_pose(conv, [float(t) for t in target_text])
                done = int(float(number))
                try:
                    motion = world.plan_move(target, speed)
                except UnreachableError:
                    report = "REFUSE"      # not run: the robot stays where it is
                    continue
                time.sleep(motion.duration_s / time_scale)
                world.arrive(motion)
                time.sleep(motion.settle_s / time_scale)
                moves += 1
            reply = cmd.ask(f"FRAME,{wobj},{conv}")
            if not reply.startswith("OK,FRAME"):
                return Outcome(False, f"FRAME refused: {reply}", moves)
            return Outcome(True, "done", moves, [float(f) for f in reply.split(",")[3:]])
        finally:
            cmd.close()
    finally:
        motion_port.close()


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


def _conventions(text: str) -> list[str]:
    names = [n.strip().upper() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in CONVENTIONS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"conventions are {', '.join(CONVENTIONS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wocfd.sim.robot_program",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--convention", type=_conventions, default=["ABB"],
                   help="UR, ABB, KUKA, FANUC or RPY; a comma-separated list runs one whole "
                        "calibration per convention, one after the other (default ABB)")
    p.add_argument("--scene", help="scene file (default: the bundled default scene)")
    p.add_argument("--command", type=_address, default=("127.0.0.1", 5020),
                   help="wocfd's command port HOST:PORT")
    p.add_argument("--program", type=_address, default=("127.0.0.1", 5021),
                   help="the robot-program port HOST:PORT (robot.port in the config)")
    p.add_argument("--wobj", type=int, default=1)
    p.add_argument("--full", action="store_true",
                   help="CAL,<wobj>,FULL: recalibrate the camera in every run")
    p.add_argument("--stream-host", default="127.0.0.1")
    p.add_argument("--stream-port", type=int, default=8080)
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="robot seconds per wall second while moving")
    p.add_argument("--transcript", help="write every line exchanged to this file")
    p.add_argument("--vanish-after", type=int, help="stop asking after this many moves")
    p.add_argument("--json", action="store_true", help="print each outcome as a JSON line")
    args = p.parse_args(argv)

    from .scene import default_scene, load_scene
    from .stream import start_stream
    from .world import SimWorld

    scene = load_scene(args.scene) if args.scene else default_scene()
    cell = _Cell(scene, SimWorld)
    stream = start_stream(cell, host=args.stream_host, port=args.stream_port)
    print(f"robot-program: camera stream {stream.url}", flush=True)
    transcript: list[str] = []
    failed = False
    try:
        for i, conv in enumerate(args.convention):
            if i:
                cell.restart()
            outcome = run_program(cell.world, conv, args.command, args.program, args.wobj,
                                  time_scale=args.time_scale, transcript=transcript,
                                  vanish_after=args.vanish_after, full=args.full)
            _print_outcome(cell.world, conv, outcome, args.json)
            failed = failed or not outcome.ok
    finally:
        stream.close()
        if args.transcript:
            with open(args.transcript, "w", encoding="ascii") as f:
                f.write("\n".join(transcript) + "\n")
    return 1 if failed else 0


class _Cell:
    """What the camera stream shows: the current world. Every run after the first starts in a
    fresh world of the same scene (robot at its start pose, the same noise), so the runs of
    several conventions are comparable with each other and with an in-process run."""

    def __init__(self, scene, make_world):
        self.scene, self.make_world = scene, make_world
        self.world = make_world(scene)

    def restart(self) -> None:
        self.world = self.make_world(self.scene)

    def render(self):
        return self.world.render()

    @property
    def clock(self):
        return self                 # the stream keeps clock.now: follow the current world

    def now(self) -> float:
        return self.world.clock.now()


def _print_outcome(world, conv: str, outcome: Outcome, as_json: bool) -> None:
    report = {"ok": outcome.ok, "message": outcome.message, "moves": outcome.moves,
              "convention": conv, "frame": outcome.frame}
    if outcome.ok:
        estimate = text_to_pose(conv, outcome.frame)
        err_mm, err_rad = geometry.frame_error(estimate, world.truth.base_T_wobj)
        report.update(error_mm=err_mm, error_deg=math.degrees(err_rad))
    print(json.dumps(report) if as_json else
          f"robot-program: {conv}: {outcome.message}, {outcome.moves} moves" +
          (f", frame {' '.join(f'{v:g}' for v in outcome.frame)}, error "
           f"{report['error_mm']:.4f} mm {report['error_deg']:.4f} deg" if outcome.ok else ""),
          flush=True)


if __name__ == "__main__":
    sys.exit(main())
