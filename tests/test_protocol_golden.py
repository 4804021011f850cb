"""Golden command-port transcripts: the examples of docs/protocol.md, replayed.

Each ``tests/data/protocol/*.txt`` is one session against a fresh scripted backend. A line is

- ``REQUEST -> REPLY``: one request line (Python escapes such as ``\\xfe`` for bytes that are
  not printable) and the exact reply the daemon sends; the request goes through the server's
  own framing (:class:`~wocfd.server.LineSplitter`) and processor, as bytes from a socket do;
- ``@ DIRECTIVE``: sets what the backend knows from then on (below);
- ``#`` a comment, or empty.

Directives: ``@ result WOBJ X Y Z ROLL PITCH YAW`` (a stored frame, mm and degrees, as
``RESULT`` replies); ``@ status FIELD...`` (what ``STATUS`` reports, e.g. ``BUSY CAL 1 45
POINTS``); ``@ refuse CODE TEXT`` / ``@ refuse off`` (how the daemon refuses to start a run);
``@ finish ok`` / ``@ finish CODE TEXT`` / ``@ finish never`` / ``@ finish PASS|FAIL MM DEG``
(how a started run ends); ``@ store broken`` (reading a stored result fails); ``@ status
crash`` (the backend raises: an internal error). Work objects 1 and 2 exist.

When a reply changes on purpose, regenerate the files and review the diff::

    pytest tests/test_protocol_golden.py --regen-golden
"""

from __future__ import annotations

import asyncio
import codecs
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from wocfd import geometry
from wocfd.errors import CommandError, ErrorCode, StoreError
from wocfd.server import CommandProcessor, JobView, LineSplitter, Status

GOLDEN = Path(__file__).parent / "data" / "protocol"
TRANSCRIPTS = sorted(GOLDEN.glob("*.txt"))
ARROW = " -> "


@dataclass
class Stored:
    base_T_wobj: np.ndarray
    work_object: int
    time_utc: str = "2026-12-20T13:20:00.123+00:00"
    details: dict = field(default_factory=lambda: {
        "uncertainty_mm": 0.0784, "uncertainty_deg": 0.05123, "residual_mm": 0.0,
        "points_mm": {"origin": [0, 0, 0], "x_axis": [1, 0, 0], "xy_plane": [0, 1, 0]}})


class TranscriptBackend:
    """The daemon as the command port sees it, set by a transcript's directives."""

    verify_timeout_s = 5.0

    def __init__(self):
        self.state = Status("IDLE")
        self.crash = False
        self.results: dict[int, Stored] = {}
        self.refusal: tuple[str, str] | None = None
        self.finish: list[str] = ["ok"]
        self.store_broken = False

    def apply(self, directive: str) -> None:
        word, *rest = directive.split()
        if word == "result":
            wobj, *pose = rest
            values = [float(v) for v in pose]
            self.results[int(wobj)] = Stored(
                geometry.pose_from_xyz_rpy_deg(values[:3], values[3:]), int(wobj))
        elif word == "status" and rest == ["crash"]:
            self.crash = True
        elif word == "status":
            state, *more = rest
            if state == "BUSY":
                self.state = Status(state, more[0], int(more[1]), int(more[2]),
                                    more[3] if len(more) > 3 else "")
            elif state in ("DONE", "ERROR"):
                self.state = Status(state, more[0], int(more[1]),
                                    code=ErrorCode(more[2]) if state == "ERROR" else "")
            elif state == "NOTREADY":
                self.state = Status(state, missing=tuple(more[0].split("+")))
            else:
                self.state = Status(state)
        elif word == "refuse":
            self.refusal = None if rest == ["off"] else (rest[0], " ".join(rest[1:]))
        elif word == "finish":
            self.finish = rest
        elif word == "store":
            self.store_broken = rest == ["broken"]
        else:
            raise ValueError(f"unknown directive {directive!r}")

    # the Backend protocol of wocfd.server
    def status(self) -> Status:
        if self.crash:
            raise ZeroDivisionError("division by zero")
        return self.state

    def work_object_ids(self):
        return {1, 2}

    def start_job(self, verb: str, wobj: int, *, full: bool) -> JobView:
        if self.refusal:
            raise CommandError(*self.refusal)
        job = JobView(verb, wobj)
        how = self.finish
        if how[0] == "never":
            return job
        if how[0] in ("PASS", "FAIL"):
            job.passed, job.drift_mm, job.drift_deg = how[0] == "PASS", float(how[1]), \
                float(how[2])
        elif how[0] != "ok":
            job.code, job.message = ErrorCode(how[0]), " ".join(how[1:])
        job.done.set()
        return job

    def abort(self, reason: str) -> bool:
        return True

    def current_result(self, wobj: int):
        if self.store_broken:
            raise StoreError(f"/var/lib/wocfd/results/wobj-{wobj}/current.json: not valid JSON")
        return self.results.get(wobj)


def request_bytes(text: str) -> bytes:
    """A transcript's request as the bytes a client sends (without the terminator)."""
    return codecs.escape_decode(text.encode("ascii"))[0]


async def replay(lines: list[str]) -> list[tuple[int, str, str | None, str]]:
    """``(line number, request, expected reply or None, reply)`` for each request line."""
    backend = TranscriptBackend()
    processor = CommandProcessor(backend)
    exchanges = []
    for number, line in enumerate(lines, 1):
        if not line.strip() or line.startswith("#"):
            continue
        if line.startswith("@ "):
            backend.apply(line[2:])
            continue
        request, arrow, expected = line.partition(ARROW)
        items = LineSplitter().feed(request_bytes(request.rstrip()) + b"\r\n")
        assert len(items) == 1, f"line {number}: not one request line: {request!r}"
        reply = await processor.handle(items[0], "golden")
        exchanges.append((number, request.rstrip(), expected if arrow else None, reply))
    return exchanges


def regenerate(path: Path, lines: list[str], exchanges) -> None:
    replies = {number: (request, reply) for number, request, _, reply in exchanges}
    width = max((len(request) for request, _ in replies.values() if len(request) <= 24),
                default=0)
    out = [f"{replies[n][0]:<{width}}{ARROW}{replies[n][1]}" if n in replies else line
           for n, line in enumerate(lines, 1)]
    path.write_text("\n".join(out) + "\n", encoding="utf-8")


def test_the_transcripts_are_there():
    names = {path.stem for path in TRANSCRIPTS}
    assert {"framing", "commands", "errors", "status"} <= names


@pytest.mark.parametrize("path", TRANSCRIPTS, ids=lambda p: p.stem)
def test_the_command_port_answers_as_the_transcript_says(path, request):
    lines = path.read_text(encoding="utf-8").splitlines()
    exchanges = asyncio.run(replay(lines))
    assert exchanges, f"{path.name}: no request lines"
    if request.config.getoption("--regen-golden"):
        regenerate(path, lines, exchanges)
        return
    wrong = [f"{path.name}:{number}: {req}\n  expected {expected}\n  got      {reply}"
             for number, req, expected, reply in exchanges if reply != expected]
    assert not wrong, "replies differ from the transcript (--regen-golden rewrites it):\n" + \
        "\n".join(wrong)


def test_a_changed_reply_fails_the_replay():
    lines = ["PING -> OK,PING,wocfd,0.0.0,proto=1"]
    [(_, _, expected, reply)] = asyncio.run(replay(lines))
    assert reply != expected and reply.startswith("OK,PING,wocfd,")
