"""The command port under hostile clients (issue 11, items 7, 8, 11-13): every test is named
after the behaviour that failed before its fix."""

import asyncio
import os
import socket

import pytest

from test_server import ScriptedBackend, Stored, _exchange, _serve, ask, run
from wocfd import geometry
from wocfd.errors import ErrorCode
from wocfd.server import LineSplitter


def _fds() -> int:
    return len(os.listdir("/proc/self/fd"))


# --- item 11: every reply ASCII and at most 79 characters ------------------------------------

def test_a_non_ascii_error_text_still_gets_an_ascii_reply():
    async def scenario():
        backend = ScriptedBackend()
        backend.refuse = ("08", "camera http://kamera-\u00e4.local/ closed the stream")
        server = await _serve(backend)
        lines = await _exchange(server.address[1], b"CAL,1\r\nPING\r\n", replies=2)
        await server.close()
        return lines
    refused, ping = run(scenario())
    assert refused.startswith(b"ER,CAL,08,camera http://kamera-?.local/"), refused
    assert ping.startswith(b"OK,PING")


def test_a_long_error_text_is_cut_at_a_word_and_leaves_no_parenthesis_open():
    from wocfd.server import cut_text, er
    reply = er("VERIFY", ErrorCode.CALIBRATION_FAILED,
               "CAMERA_CHECK: camera moved since its calibration, run CAL,n,FULL (cached camera "
               "model: the centred cusp moved 0.93 px)")
    assert reply == "ER,VERIFY,07,CAMERA_CHECK: camera moved since its calibration; run CAL;n;FULL"
    assert cut_text("word " * 30).endswith("word") and len(cut_text("word " * 30)) <= 79
    assert cut_text("x" * 100) == "x" * 79          # no word to end at: the plain cut
    assert cut_text("short (open") == "short (open"   # what fits is never changed


@pytest.mark.parametrize("line", [b"RESULT,1", b"POSE,1"])
def test_an_ok_reply_of_a_huge_stored_value_never_exceeds_79_characters(line):
    backend = ScriptedBackend()
    huge = geometry.pose_from_xyz_rpy_deg([-98765432100.0, -98765432100.0, -98765432100.0],
                                          [-179.9999, -89.0, -179.9999])
    backend.results[1] = Stored(huge)
    reply = ask(backend, line)
    assert len(reply) <= 79 and reply.isascii(), reply
    assert reply.startswith(("ER,RESULT,13,", "(13,0,0,0,0,0,0)")), reply


# --- item 12: POSE always answers a 7-value tuple ---------------------------------------------

@pytest.mark.parametrize("line, code", [
    (b"POSE,,1", 3), (b"POSE,1,", 3), (b"pose , ,1", 3),
    (b"POSE,1" + b" " * 300, 11), (b"POSE,\xe4", 11),
])
def test_a_malformed_pose_line_still_gets_a_pose_tuple(line, code):
    item = LineSplitter().feed(line + b"\n")[0]
    assert ask(ScriptedBackend(), item) == f"({code},0,0,0,0,0,0)"


# --- item 13: "::" listens on every interface, IPv4 included ----------------------------------

def test_bind_to_all_ipv6_addresses_also_accepts_ipv4_clients():
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    import ipaddress

    async def scenario():
        from test_server import CommandProcessor, CommandServer
        server = CommandServer(CommandProcessor(ScriptedBackend()), bind="::", port=0,
                               networks=[ipaddress.ip_network("127.0.0.0/8")])
        try:
            await server.start()
        except OSError as err:
            pytest.skip(f"no IPv6 here: {err}")
        lines = await _exchange(server.address[1], b"PING\n")
        await server.close()
        return lines
    assert run(scenario())[0].startswith(b"OK,PING")


# --- item 7: clients that never read their replies are closed for real -----------------------

async def _non_reader(port: int, source: str) -> socket.socket:
    """A client that floods requests and never reads: a tiny receive buffer fills at once."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    sock.bind((source, 0))
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    sock.setblocking(True)
    sock.settimeout(2.0)
    try:
        sock.sendall(b"HELP\n" * 6000)
    except OSError:  # the send timed out: the buffers are full, as intended
        pass
    return sock


def test_a_dropped_non_reading_client_frees_its_descriptor():
    async def scenario():
        server = await _serve(ScriptedBackend(), max_clients=4)
        server.write_timeout_s = 0.3
        port = server.address[1]
        await asyncio.sleep(0.1)
        baseline = _fds()
        hogs = []
        for i in range(6):
            hogs.append(await _non_reader(port, f"127.0.0.{10 + i}"))
            await asyncio.sleep(0.5)
        await asyncio.sleep(1.0)
        # our own client sockets are still open (6): the server's side must be gone
        leaked = _fds() - baseline - len(hogs)
        ping = await _exchange(port, b"PING\n")
        for sock in hogs:
            sock.close()
        await server.close()
        return leaked, ping
    leaked, ping = run(scenario())
    assert leaked <= 0, f"{leaked} server-side sockets of dropped clients still open"
    assert ping[0].startswith(b"OK,PING")


# --- item 8: stalled partial lines never evict the controller ---------------------------------

async def _controller(port):
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(b"PING\n")
    assert (await reader.readline()).startswith(b"OK,PING")
    return reader, writer


def test_clients_stalled_mid_line_are_evicted_before_the_controller():
    async def scenario():
        server = await _serve(ScriptedBackend(), max_clients=3)
        port = server.address[1]
        reader, writer = await _controller(port)
        stalled = []
        for i in range(5):  # each newcomer at the limit: the controller idles longest
            r, w = await asyncio.open_connection("127.0.0.1", port,
                                                 local_addr=(f"127.0.0.{20 + i}", 0))
            w.write(b"PIN")
            stalled.append((r, w))
            await asyncio.sleep(0.05)
        writer.write(b"STATUS\n")
        status = await asyncio.wait_for(reader.readline(), 5)
        for _, w in stalled + [(reader, writer)]:
            w.close()
        await server.close()
        return status
    assert run(scenario()) == b"OK,STATUS,IDLE\r\n"


def test_one_address_cannot_take_every_client_slot():
    async def scenario():
        server = await _serve(ScriptedBackend(), max_clients=6, max_clients_per_address=2)
        port = server.address[1]
        reader, writer = await _controller(port)
        held = []
        for _ in range(8):  # all from one address, each sends a complete request
            r, w = await asyncio.open_connection("127.0.0.1", port,
                                                 local_addr=("127.0.0.30", 0))
            w.write(b"PING\n")
            await r.readline()
            held.append((r, w))
        await asyncio.sleep(0.1)
        count = server.client_count
        writer.write(b"STATUS\n")
        status = await asyncio.wait_for(reader.readline(), 5)
        for _, w in held + [(reader, writer)]:
            w.close()
        await server.close()
        return count, status
    count, status = run(scenario())
    assert count == 3 and status == b"OK,STATUS,IDLE\r\n"


def test_the_unit_bounds_descriptors_and_memory():
    from test_systemd import unit_sections
    service = unit_sections()["Service"]
    assert int(service["LimitNOFILE"]) >= 16 * 4 + 64  # max_clients' sockets and the rest
    assert service["MemoryMax"].endswith(("M", "G"))
