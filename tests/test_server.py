"""The command-port protocol layer against a scripted backend (the daemon itself is tested in
test_daemon.py, as a subprocess with the real engine and the simulator)."""

import asyncio
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from urscript import socket_read_ascii_float
from wocfd import geometry
from wocfd.errors import CommandError, ErrorCode, StoreError
from wocfd.server import (CommandProcessor, CommandServer, JobView, LineSplitter,
                          Rejected, Status, fixed, parse_request, peer_allowed, pose_tuple,
                          quote)

FRAME = geometry.pose_from_xyz_rpy_deg([412.0, -125.0, 30.0], [180.0, 0.0, 90.0])


# --- framing ---------------------------------------------------------------------------------

def test_every_terminator_ends_a_line_and_empty_lines_vanish():
    s = LineSplitter()
    assert s.feed(b"PING\r\nSTATUS\rHELP\nABORT\0\r\n\n\n") == [b"PING", b"STATUS", b"HELP",
                                                                 b"ABORT"]


def test_lines_split_across_reads():
    s = LineSplitter()
    out = []
    for byte in b"CAL,1\r\nPOSE,1\r\n":
        out += s.feed(bytes([byte]))
    assert out == [b"CAL,1", b"POSE,1"]


def test_an_over_long_line_is_rejected_once_and_discarded_to_its_end():
    s = LineSplitter(limit=256)
    assert s.feed(b"A" * 256 + b"\n") == [b"A" * 256]
    out = s.feed(b"B" * 300)
    assert len(out) == 1 and isinstance(out[0], Rejected) and out[0].reason == "line too long"
    assert s.feed(b"B" * 10000) == []
    assert s.feed(b"BBB\nPING\n") == [b"PING"]


def test_a_megabyte_line_keeps_the_buffer_bounded():
    s = LineSplitter()
    out = []
    for _ in range(256):
        out += s.feed(b"x" * 4096)
        assert len(s._buf) <= 256
    out += s.feed(b"\nPING\n")
    assert [type(o) for o in out] == [Rejected, bytes] and out[1] == b"PING"


@pytest.mark.parametrize("line", [b"PING\xff", "STATUS\u00e9".encode(), b"CAL\x07,1",
                                  b"\x1b[A"])
def test_non_ascii_is_rejected(line):
    (item,) = LineSplitter().feed(line + b"\n")
    assert isinstance(item, Rejected) and item.reason == "not ASCII"


def test_quote_is_short_and_escaped():
    assert quote(b"PI\xffNG") == "'PI\\xffNG'"
    assert quote(b"x" * 1000).endswith("... (1000 bytes)")
    assert len(quote(b"x" * 1000)) < 100


# --- parsing and formatting ------------------------------------------------------------------

@pytest.mark.parametrize("line, verb, args", [
    (b"CAL,1", "CAL", ("1",)),
    (b"cal , 1 ,full", "CAL", ("1", "FULL")),
    (b"calibrate work object 1", "CAL", ("1",)),
    (b"CALW 1 120", "CALW", ("1", "120")),
    (b"get result 1", "RESULT", ("1",)),
    (b"  status  ", "STATUS", ()),
    (b"version", "PING", ()),
])
def test_parse_request(line, verb, args):
    request = parse_request(line)
    assert (request.verb, request.args) == (verb, args)


def test_an_empty_field_is_an_invalid_argument():
    with pytest.raises(CommandError) as err:
        parse_request(b"CAL,,1")
    assert err.value.code is ErrorCode.INVALID_ARGUMENT


def test_fixed_point_numbers():
    assert fixed(0.1234567, 6) == "0.123457"
    assert fixed(-0.0000001, 6) == "0.000000"
    assert fixed(-1e-3, 3) == "-0.001"
    assert fixed(1e20, 3) == "100000000000000000000.000"
    with pytest.raises(ValueError):
        fixed(math.nan, 3)


def test_numbers_ignore_the_locale():
    import locale
    old = locale.setlocale(locale.LC_ALL)
    for name in ("de_DE.UTF-8", "de_DE.utf8", "fr_FR.UTF-8"):
        try:
            locale.setlocale(locale.LC_ALL, name)
            break
        except locale.Error:
            continue
    else:
        pytest.skip("no comma-decimal locale installed")
    try:
        assert fixed(1234.5, 3) == "1234.500"
        assert "," not in pose_tuple(FRAME)[3:].replace(",", "")
    finally:
        locale.setlocale(locale.LC_ALL, old)


def test_pose_tuple_reads_back_in_urscript_units():
    reply = pose_tuple(FRAME)
    values, rest = socket_read_ascii_float(reply.encode() + b"\r\n", 7)
    assert values[0] == 7 and values[1] == 0
    np.testing.assert_allclose(values[2:5], [0.412, -0.125, 0.030], atol=1e-6)
    np.testing.assert_allclose(geometry.rotvec_to_matrix(values[5:8]), FRAME[:3, :3], atol=1e-6)
    assert rest == b"\r\n"
    assert len(reply) < 80


def test_error_pose_tuple_reads_back_as_status():
    values, _ = socket_read_ascii_float(pose_tuple(None, 6).encode() + b"\n", 7)
    assert values == [7, 6, 0, 0, 0, 0, 0, 0]


def test_the_urscript_model_fails_like_the_manual_says():
    assert socket_read_ascii_float(b"(1,2,3)", 4)[0][0] == 0
    assert socket_read_ascii_float(b"(1,2e-3)", 2)[0][0] == 0
    assert socket_read_ascii_float(b"OK,POSE(1,2)", 2)[0][0] == 0
    assert socket_read_ascii_float(b"(1,2", 2)[0][0] == 0
    assert socket_read_ascii_float(b"\r\n( 1.414 , 3.14159, 1.616, 0.0 )", 4)[0] == \
        [4, 1.414, 3.14159, 1.616, 0.0]


# --- the processor ---------------------------------------------------------------------------

@dataclass
class Stored:
    base_T_wobj: np.ndarray
    work_object: int = 1
    time_utc: str = "2026-12-20T13:20:00.123+00:00"
    details: dict = field(default_factory=lambda: {
        "uncertainty_mm": 0.0784, "uncertainty_deg": 0.05123, "residual_mm": 0.0,
        "points_mm": {"origin": [0, 0, 0], "x_axis": [1, 0, 0], "xy_plane": [0, 1, 0]}})


class ScriptedBackend:
    """Answers as the daemon would; jobs finish when the test says so."""

    verify_timeout_s = 5.0

    def __init__(self):
        self.state = Status("IDLE")
        self.results = {1: Stored(FRAME)}
        self.started = []
        self.aborts = []
        self.job = None
        self.refuse = None
        self.store_broken = False

    def status(self):
        return self.state

    def work_object_ids(self):
        return {1, 2}

    def start_job(self, verb, wobj, *, full):
        if self.refuse:
            raise CommandError(*self.refuse)
        self.started.append((verb, wobj, full))
        self.job = JobView(verb, wobj)
        return self.job

    def abort(self, reason):
        self.aborts.append(reason)
        return True

    def current_result(self, wobj):
        if self.store_broken:
            raise StoreError("/var/lib/wocfd/results/wobj-1/current.json: not valid JSON")
        return self.results.get(wobj)


def run(coro):
    return asyncio.run(coro)


def ask(backend, line):
    return run(CommandProcessor(backend).handle(line if isinstance(line, Rejected) else line))


@pytest.mark.parametrize("line, reply", [
    (b"PING", "OK,PING,wocfd,0.1.0,proto=1"),
    (b"HELP", "OK,HELP,PING STATUS CAL CALW RESULT POSE FRAME QUALITY VERIFY ABORT HELP"),
    (b"STATUS", "OK,STATUS,IDLE"),
    (b"ABORT", "OK,ABORT"),
    (b"RESULT,1", "OK,RESULT,1,412.000,-125.000,30.000,180.0000,0.0000,90.0000"),
    (b"RESULT,2", "ER,RESULT,06,no result for work object 2"),
    (b"RESULT,3", "ER,RESULT,03,no work object 3"),
    (b"RESULT,x", "ER,RESULT,03,work object must be a number"),
    (b"RESULT", "ER,RESULT,02,takes 1 argument"),
    (b"PING,1", "ER,PING,02,takes 0 arguments"),
    (b"FRAME,1,UR", "OK,FRAME,1,0.412000,-0.125000,0.030000,2.221441,2.221441,0.000000"),
    (b"FRAME,1,abb", "OK,FRAME,1,412.000,-125.000,30.000,0.00000,0.70711,0.70711,0.00000"),
    (b"FRAME,1,KUKA", "OK,FRAME,1,412.000,-125.000,30.000,90.0000,0.0000,180.0000"),
    (b"FRAME,1,FANUC", "OK,FRAME,1,412.000,-125.000,30.000,180.0000,0.0000,90.0000"),
    (b"FRAME,1,RPY", "OK,FRAME,1,412.000,-125.000,30.000,180.0000,0.0000,90.0000"),
    (b"FRAME,1,YASKAWA",
     "ER,FRAME,03,unknown convention 'YASKAWA'; one of UR; ABB; KUKA; FANUC; RPY"),
    (b"FRAME,2,ABB", "ER,FRAME,06,no result for work object 2"),
    (b"FRAME,1", "ER,FRAME,02,takes 2 arguments"),
    (b"POSE,2", "(6,0,0,0,0,0,0)"),
    (b"QUALITY,1", "OK,QUALITY,1,0.078,0.0512,0.000,3,2026-12-20T13:20:00.123+00:00"),
    (b"QUALITY,2", "ER,QUALITY,06,no result for work object 2"),
    (b"QUALITY", "ER,QUALITY,02,takes 1 argument"),
    (b"POSE,9", "(3,0,0,0,0,0,0)"),
    (b"POSE", "(2,0,0,0,0,0,0)"),
    (b"FROB,1", "ER,FROB,01,unknown command; HELP lists them"),
    (b"\"%;", "ER,?,01,unknown command; HELP lists them"),
    (b"CAL,1,FAST", "ER,CAL,03,unknown option FAST; only FULL"),
    (b"CALW,1,1e3", "ER,CALW,03,timeout must be seconds (e.g. 120)"),
    (b"CALW,1,-5", "ER,CALW,03,timeout must be seconds (e.g. 120)"),
    (b"CALW,1,0", "ER,CALW,03,timeout must be in (0; 86400] s"),
    (b"CALW,1", "ER,CALW,02,takes 2-3 arguments"),
    (b"CAL,,1", "ER,?,03,empty field"),
])
def test_replies(line, reply):
    assert ask(ScriptedBackend(), line) == reply


def test_the_error_codes_are_the_documented_table():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    rows = dict(re.findall(r"^\| (\d\d) \| ([^|]+?) \|", doc, re.MULTILINE))
    assert sorted(rows) == [code.value for code in ErrorCode]
    for code in ErrorCode:  # the table may explain more in brackets or after a colon
        assert re.sub(r" \([^)]*\)", "", rows[code.value]).startswith(code.text), code


def test_an_error_code_is_its_two_digits_on_the_wire():
    code = ErrorCode.CALIBRATION_FAILED
    assert (code, str(code), f"{code}", ",".join(["ER", code])) == ("07",) * 3 + ("ER,07",)
    assert ErrorCode("07") is code and CommandError("07", "x").code is code
    with pytest.raises(ValueError):
        CommandError("14", "no such code")


def test_rejected_input_gets_code_11():
    assert ask(ScriptedBackend(), Rejected("line too long", b"x", -1)) == "ER,?,11,line too long"


@pytest.mark.parametrize("status, reply", [
    (Status("BUSY", "CAL", 1, 45, "POINTS"), "OK,STATUS,BUSY,CAL,1,45,POINTS"),
    (Status("DONE", "CAL", 1), "OK,STATUS,DONE,CAL,1"),
    (Status("ERROR", "VERIFY", 2, code=ErrorCode.CALIBRATION_FAILED),
     "OK,STATUS,ERROR,VERIFY,2,07"),
    (Status("NOTREADY", missing=("robot", "camera")), "OK,STATUS,NOTREADY,robot+camera"),
])
def test_status_replies(status, reply):
    backend = ScriptedBackend()
    backend.state = status
    assert ask(backend, b"STATUS") == reply


def test_cal_starts_a_job_and_answers_at_once():
    backend = ScriptedBackend()
    assert ask(backend, b"CAL,1") == "OK,CAL,1"
    assert ask(backend, b"cal,2,full") == "OK,CAL,2"
    assert backend.started == [("CAL", 1, False), ("CAL", 2, True)]


def test_refusals_carry_the_backends_code():
    backend = ScriptedBackend()
    backend.refuse = (ErrorCode.BUSY, "busy: CAL of work object 1")
    assert ask(backend, b"CAL,1") == "ER,CAL,04,busy: CAL of work object 1"
    assert ask(backend, b"CALW,1,10") == "ER,CALW,04,busy: CAL of work object 1"


def test_calw_waits_for_the_job():
    async def scenario():
        backend = ScriptedBackend()
        proc = CommandProcessor(backend)
        ok_task = asyncio.create_task(proc.handle(b"CALW,1,30"))
        await asyncio.sleep(0.01)
        assert not ok_task.done()
        backend.job.done.set()
        assert await ok_task == "OK,CALW,1"
        fail_task = asyncio.create_task(proc.handle(b"CALW,1,30,FULL"))
        await asyncio.sleep(0.01)
        backend.job.code = ErrorCode.CALIBRATION_FAILED
        backend.job.message = "POINTS: feature lost, in view 2"
        backend.job.done.set()
        assert await fail_task == "ER,CALW,07,POINTS: feature lost; in view 2"
    run(scenario())


def test_calw_timeout_aborts_the_run():
    backend = ScriptedBackend()
    assert ask(backend, b"CALW,1,0.05") == "ER,CALW,10,no result within 0.05 s; aborted"
    assert backend.aborts == ["CALW timeout after 0.05 s"]


def test_verify_reports_drift_and_verdict():
    async def scenario(passed):
        backend = ScriptedBackend()
        task = asyncio.create_task(CommandProcessor(backend).handle(b"VERIFY,1"))
        await asyncio.sleep(0.01)
        job = backend.job
        job.drift_mm, job.drift_deg, job.passed = 0.0123, 0.00456, passed
        job.done.set()
        return await task
    assert run(scenario(True)) == "OK,VERIFY,1,PASS,0.012,0.0046"
    assert run(scenario(False)) == "OK,VERIFY,1,FAIL,0.012,0.0046"


def test_an_unreadable_store_is_code_13_never_a_crash():
    backend = ScriptedBackend()
    backend.store_broken = True
    assert ask(backend, b"RESULT,1") == "ER,RESULT,13,stored result unreadable; see log"
    assert ask(backend, b"POSE,1") == "(13,0,0,0,0,0,0)"


def test_an_internal_error_is_code_99_and_logged(caplog):
    backend = ScriptedBackend()
    backend.status = lambda: 1 / 0
    assert ask(backend, b"STATUS") == "ER,STATUS,99,internal error; see log"
    assert "ZeroDivisionError" in caplog.text


def test_rejections_are_logged_with_the_input_quoted(caplog):
    ask(ScriptedBackend(), b"FROB,\x41")
    ask(ScriptedBackend(), LineSplitter().feed(b"\xfe\xff\n")[0])
    assert "unknown command 'FROB,A'" in caplog.text
    assert "rejected input (not ASCII): '\\xfe\\xff'" in caplog.text


def test_every_reply_fits_an_abb_string():
    backend = ScriptedBackend()
    backend.refuse = (ErrorCode.NOT_READY, "robot: " + "connection refused " * 10)
    assert len(ask(backend, b"CAL,1")) < 80
    assert all(len(f"ER,CALW,{code},{code.text}") < 80 for code in ErrorCode)


# --- the listener ----------------------------------------------------------------------------

def test_peer_allowed():
    import ipaddress
    nets = [ipaddress.ip_network("127.0.0.0/8"), ipaddress.ip_network("192.168.1.0/24")]
    assert peer_allowed("127.0.0.1", nets)
    assert peer_allowed("::ffff:192.168.1.7", nets)
    assert not peer_allowed("192.168.2.1", nets)
    assert not peer_allowed("::1", nets)
    assert not peer_allowed("garbage", nets)


async def _serve(backend, **kw):
    import ipaddress
    nets = kw.pop("networks", [ipaddress.ip_network("127.0.0.0/8")])
    server = CommandServer(CommandProcessor(backend), bind="127.0.0.1", port=0, networks=nets,
                           **kw)
    await server.start()
    return server


async def _exchange(port, data, *, source="127.0.0.1", replies=1):
    reader, writer = await asyncio.open_connection("127.0.0.1", port,
                                                   local_addr=(source, 0))
    writer.write(data)
    try:
        lines = [await asyncio.wait_for(reader.readline(), 5) for _ in range(replies)]
    except ConnectionResetError:  # refused: closed with our request unread
        lines = [b""]
    writer.close()
    return lines


def test_listener_serves_several_clients_with_the_configured_terminator():
    async def scenario():
        server = await _serve(ScriptedBackend(), terminator=b"\n")
        port = server.address[1]
        replies = await asyncio.gather(*[_exchange(port, b"PING\r\nSTATUS\r\n", replies=2)
                                         for _ in range(6)])
        await server.close()
        return replies
    for lines in run(scenario()):
        assert lines == [b"OK,PING,wocfd,0.1.0,proto=1\n", b"OK,STATUS,IDLE\n"]


def test_listener_refuses_clients_outside_the_allowed_networks():
    import ipaddress

    async def scenario():
        server = await _serve(ScriptedBackend(),
                              networks=[ipaddress.ip_network("127.0.0.2/32")])
        port = server.address[1]
        allowed = await _exchange(port, b"PING\r\n", source="127.0.0.2")
        refused = await _exchange(port, b"PING\r\n", source="127.0.0.1")
        await server.close()
        return allowed, refused
    allowed, refused = run(scenario())
    assert allowed == [b"OK,PING,wocfd,0.1.0,proto=1\r\n"]
    assert refused == [b""]


def test_at_the_client_limit_the_longest_idle_client_makes_room():
    async def scenario():
        server = await _serve(ScriptedBackend(), max_clients=2)
        port = server.address[1]
        held = [await asyncio.open_connection("127.0.0.1", port) for _ in range(2)]
        for reader, writer in held:
            writer.write(b"PING\n")
            await reader.readline()
        newcomer = await _exchange(port, b"PING\n")
        oldest = await asyncio.wait_for(held[0][0].read(), 5)
        held[1][1].write(b"PING\n")
        second = await held[1][0].readline()
        for _, writer in held:
            writer.close()
        await server.close()
        return newcomer, oldest, second
    newcomer, oldest, second = run(scenario())
    assert newcomer[0].startswith(b"OK,PING") and second.startswith(b"OK,PING")
    assert oldest == b""


def test_at_the_client_limit_with_every_client_busy_a_newcomer_is_refused():
    async def scenario():
        backend = ScriptedBackend()
        server = await _serve(backend, max_clients=1)
        port = server.address[1]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b"CALW,1,30\n")
        await asyncio.sleep(0.05)
        refused = await _exchange(port, b"PING\n")
        backend.job.done.set()
        answer = await reader.readline()
        writer.close()
        await server.close()
        return refused, answer
    refused, answer = run(scenario())
    assert refused == [b""] and answer == b"OK,CALW,1\r\n"


def test_half_closed_client_still_gets_its_replies():
    async def scenario():
        server = await _serve(ScriptedBackend())
        reader, writer = await asyncio.open_connection("127.0.0.1", server.address[1])
        writer.write(b"PING\nSTATUS\n")
        writer.write_eof()
        data = await asyncio.wait_for(reader.read(), 5)
        writer.close()
        await server.close()
        return data
    assert run(scenario()) == b"OK,PING,wocfd,0.1.0,proto=1\r\nOK,STATUS,IDLE\r\n"
