"""The Modbus/TCP face of ``wocfd serve``, driven the way a PLC drives it.

The PLC side is pyModbusTCP (not pymodbus, the face's own library) and is written from
docs/plc.md: the addresses below are the document's, nothing is imported from the face.
"""

from __future__ import annotations

import math
import re
import signal
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from pyModbusTCP.client import ModbusClient

from daemonproc import DaemonProcess
from wocfd import geometry
from wocfd.config import parse_config, pose_to_mapping
from wocfd.errors import ConfigError
from wocfd.sim.scene import default_scene

# --- docs/plc.md, "Register map" (0-based protocol addresses) ---------------------------------
CMD_SEQ, CMD_CODE, CMD_WOBJ, CMD_SESSION, SEL_WOBJ = 0, 1, 2, 3, 4
VERSION, SESSION, ACK_SEQ, ACK_CODE, STATE, FLAGS = 10, 11, 12, 13, 14, 15
RUN_SEQ, RUN_CODE, RUN_WOBJ, PROGRESS, RUN_ERROR, STEP, VERDICT = 16, 17, 18, 19, 20, 21, 22
DRIFT_MM_F, DRIFT_DEG_F, DRIFT_UM_I, DRIFT_DEG_I = 24, 26, 28, 30
RES_WOBJ, RES_STATUS, FRAME_F, FRAME_I = 40, 41, 42, 54
UNC_MM_F, UNC_DEG_F, RESID_MM_F, UNC_UM_I, UNC_DEG_I, RESID_UM_I, TIME_U = \
    66, 68, 70, 72, 74, 76, 78
MAP_SIZE = 80
CAL, CAL_FULL, VERIFY, ABORT = 1, 2, 3, 4
IDLE, BUSY, DONE, ERROR, NOTREADY = 0, 1, 2, 3, 4
READY_BIT, NOTREADY_BIT, ROBOT_BIT, CAMERA_BIT, PASS_BIT = 1, 16, 32, 64, 128

FACE = re.compile(r"Modbus/TCP face on 127\.0\.0\.1:(\d+)")


def f32(regs, at):
    return struct.unpack(">f", struct.pack(">HH", regs[at], regs[at + 1]))[0]


def i32(regs, at):
    return struct.unpack(">i", struct.pack(">HH", regs[at], regs[at + 1]))[0]


def u32(regs, at):
    return (regs[at] << 16) | regs[at + 1]


class Plc:
    """A PLC program's view of the face: read the map, write a request, wait."""

    def __init__(self, port: int, unit: int = 1):
        self.client = ModbusClient(host="127.0.0.1", port=port, unit_id=unit, timeout=10,
                                   auto_open=True, auto_close=False)

    def read(self) -> list[int]:
        regs = self.client.read_holding_registers(0, MAP_SIZE)
        assert regs is not None, (self.client.last_error_as_txt, self.client.last_except)
        return regs

    def request(self, seq: int, code: int, wobj: int, session: int | None = None) -> list[int]:
        """Write the command block in one FC16 and return the map once ACK_SEQ says seq."""
        if session is None:
            session = self.read()[SESSION]
        assert self.client.write_multiple_registers(CMD_SEQ, [seq, code, wobj, session])
        return self.wait(lambda r: r[ACK_SEQ] == seq, timeout=5)

    def wait(self, predicate, timeout: float = 120.0) -> list[int]:
        deadline = time.monotonic() + timeout
        while True:
            regs = self.read()
            if predicate(regs):
                return regs
            assert time.monotonic() < deadline, f"map never matched: {regs[10:24]}"
            time.sleep(0.02)

    def close(self) -> None:
        self.client.close()


def face_port(daemon: DaemonProcess) -> int:
    deadline = time.monotonic() + 10
    while not (match := FACE.search(daemon.log)):
        assert time.monotonic() < deadline, daemon.log[-2000:]
        time.sleep(0.05)
    return int(match.group(1))


#: the faces are under test, not the acceptance gates: the default scene's runs with a cached
#: camera calibration come close to the default 0.3 mm (tests/test_calibration*.py test them)
LOOSE_GATES = {"accept": {"max_uncertainty_mm": 1.0, "max_uncertainty_deg": 0.5}}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """One simulated cell with the Modbus face, shared in order by the tests below."""
    workdir = tmp_path_factory.mktemp("plc-cell")
    path = sim_config(workdir, calibration=LOOSE_GATES, plc={})
    daemon = DaemonProcess(workdir, "--config", str(path), "--modbus-port", "0").start()
    plc = Plc(face_port(daemon))
    plc.wait(lambda r: r[STATE] == IDLE, timeout=30)
    yield daemon, plc
    plc.close()
    assert daemon.stop() == 0
    assert "Traceback" not in daemon.log


def runs_started(daemon: DaemonProcess) -> int:
    return len(re.findall(r"(CAL|VERIFY) work object \d+ started", daemon.log))


def test_the_map_identifies_itself_and_shows_an_idle_cell(cell):
    _, plc = cell
    regs = plc.read()
    assert regs[VERSION] == 1 and regs[SESSION] != 0
    assert regs[STATE] == IDLE and regs[FLAGS] & READY_BIT
    assert regs[ACK_SEQ] == 0 and regs[RUN_SEQ] == 0
    assert regs[RES_STATUS] == 6  # no work object selected, no run yet
    assert plc.client.read_input_registers(0, MAP_SIZE) == regs  # FC4 reads the same memory


def test_refused_requests_give_the_command_ports_codes_and_move_nothing(cell):
    daemon, plc = cell
    session = plc.read()[SESSION]
    assert plc.request(1, VERIFY, 1)[ACK_CODE] == 6          # nothing stored to verify
    assert plc.request(2, CAL, 7)[ACK_CODE] == 3             # no work object 7
    assert plc.request(3, 9, 1)[ACK_CODE] == 1               # no command 9
    assert plc.request(4, CAL, 1, session=session ^ 0x5A5A)[ACK_CODE] == 3  # stale session
    # writes outside the command block: exception 2, nothing applied
    assert not plc.client.write_single_register(ACK_SEQ, 99)
    assert plc.client.last_except == 2
    assert not plc.client.write_multiple_registers(CMD_SESSION, [session, 1, 5])
    assert plc.client.last_except == 2
    assert plc.client.read_holding_registers(0, MAP_SIZE + 1) is None
    assert plc.client.last_except == 2
    assert plc.client.read_coils(0, 8) is None
    assert plc.client.last_except == 1
    regs = plc.read()
    assert regs[ACK_SEQ] == 4 and regs[CMD_SESSION] == session ^ 0x5A5A
    assert regs[STATE] == IDLE and runs_started(daemon) == 0
    assert daemon.ask("STATUS") == "OK,STATUS,IDLE"


def test_a_whole_calibration_over_modbus_with_busy_and_the_stored_frame(cell):
    daemon, plc = cell
    seq = plc.read()[ACK_SEQ] + 1
    regs = plc.request(seq, CAL_FULL, 1)
    assert regs[ACK_CODE] == 0
    assert regs[STATE] == BUSY and regs[RUN_SEQ] == seq and regs[RUN_CODE] == CAL_FULL
    assert regs[RUN_WOBJ] == 1 and not regs[FLAGS] & READY_BIT
    # one run at a time, whoever asks
    assert plc.request(seq + 1, CAL, 1)[ACK_CODE] == 4
    assert daemon.ask("CAL,1").startswith("ER,CAL,04,busy")
    progress = plc.wait(lambda r: r[PROGRESS] > 0 and r[STEP] > 0)
    assert progress[STATE] == BUSY
    regs = plc.wait(lambda r: r[STATE] != BUSY)
    assert regs[STATE] == DONE, daemon.log[-3000:]
    assert regs[RUN_SEQ] == seq and regs[RUN_ERROR] == 0 and regs[PROGRESS] == 100
    assert regs[RES_WOBJ] == 1 and regs[RES_STATUS] == 0
    # the frame is the command port's RESULT, float32 and int32 alike
    fields = daemon.ask("RESULT,1").split(",")[3:]
    expected = [float(v) for v in fields]
    floats = [f32(regs, FRAME_F + 2 * i) for i in range(6)]
    ints = [i32(regs, FRAME_I + 2 * i) for i in range(6)]
    assert np.allclose(floats[:3], expected[:3], atol=1e-3)
    assert np.allclose(floats[3:], expected[3:], atol=1e-4)
    assert np.allclose(np.array(ints[:3]) / 1000.0, expected[:3], atol=1.5e-3)
    assert np.allclose(np.array(ints[3:]) / 10000.0, expected[3:], atol=1.5e-4)
    base_T_wobj = geometry.pose_from_xyz_rpy_deg(floats[:3], floats[3:])
    pose = daemon.ask("POSE,1")
    assert pose.startswith("(0,")
    unc_mm, resid_mm = f32(regs, UNC_MM_F), f32(regs, RESID_MM_F)
    assert 0.0 < unc_mm < 1.0 and 0.0 <= resid_mm < unc_mm
    assert abs(i32(regs, UNC_UM_I) - unc_mm * 1000.0) <= 1
    assert 0.0 < f32(regs, UNC_DEG_F) < 1.0
    assert abs(u32(regs, TIME_U) - time.time()) < 120
    assert np.isfinite(base_T_wobj).all()


def test_writing_the_same_request_again_starts_nothing(cell):
    daemon, plc = cell
    before = plc.read()
    started = runs_started(daemon)
    seq = before[ACK_SEQ]
    assert plc.client.write_multiple_registers(CMD_SEQ, [seq, CAL, 1, before[SESSION]])
    time.sleep(0.3)
    regs = plc.read()
    assert regs[ACK_SEQ] == seq and regs[ACK_CODE] == before[ACK_CODE]
    assert regs[STATE] == DONE and runs_started(daemon) == started


def test_verify_over_modbus_reports_drift_and_verdict(cell):
    daemon, plc = cell
    seq = plc.read()[ACK_SEQ] + 1
    regs = plc.request(seq, VERIFY, 1)
    assert regs[ACK_CODE] == 0 and regs[RUN_CODE] == VERIFY
    regs = plc.wait(lambda r: r[STATE] != BUSY)
    assert regs[STATE] == DONE and regs[RUN_SEQ] == seq, daemon.log[-3000:]
    assert regs[VERDICT] == 1 and regs[FLAGS] & PASS_BIT
    drift_mm, drift_deg = f32(regs, DRIFT_MM_F), f32(regs, DRIFT_DEG_F)
    assert 0.0 <= drift_mm < 0.5 and 0.0 <= drift_deg < 0.1
    assert abs(i32(regs, DRIFT_UM_I) - drift_mm * 1000.0) <= 1
    assert abs(i32(regs, DRIFT_DEG_I) - drift_deg * 10000.0) <= 1
    assert regs[RES_STATUS] == 0  # VERIFY leaves the stored frame as it was


def test_abort_over_modbus_ends_the_run_with_code_12(cell):
    daemon, plc = cell
    seq = plc.read()[ACK_SEQ] + 1
    assert plc.request(seq, CAL_FULL, 1)[ACK_CODE] == 0
    plc.wait(lambda r: r[STATE] == BUSY and r[PROGRESS] > 0)
    assert plc.request(seq + 1, ABORT, 0)[ACK_CODE] == 0
    regs = plc.wait(lambda r: r[STATE] != BUSY, timeout=30)
    assert regs[STATE] == ERROR and regs[RUN_ERROR] == 12 and regs[RUN_SEQ] == seq
    assert daemon.ask("STATUS") == "OK,STATUS,ERROR,CAL,1,12"
    assert regs[RES_STATUS] == 0  # the frame stored before is still there


def test_a_restarted_plc_resumes_from_ack_seq_or_resets_with_zero(cell):
    daemon, plc = cell
    started = runs_started(daemon)
    # rule 1: a restarted PLC reads ACK_SEQ and goes on from ACK_SEQ + 1
    restarted = Plc(plc.client.port)
    regs = restarted.read()
    seq = regs[ACK_SEQ] + 1
    assert restarted.request(seq, ABORT, 0)[ACK_CODE] == 0
    # a PLC whose counter restarted at a number already answered is ignored ...
    session = regs[SESSION]
    assert restarted.client.write_multiple_registers(CMD_SEQ, [seq, CAL, 1, session])
    time.sleep(0.3)
    assert restarted.read()[ACK_SEQ] == seq and runs_started(daemon) == started
    # rule 2: ... so it writes CMD_SEQ 0 first, which resets the handshake, then starts at 1
    assert restarted.client.write_single_register(CMD_SEQ, 0)
    regs = restarted.read()
    assert regs[ACK_SEQ] == 0 and regs[ACK_CODE] == 0
    assert regs[STATE] == ERROR and regs[RUN_ERROR] == 12  # the last run is still shown
    assert restarted.request(1, CAL, 7)[ACK_CODE] == 3
    # selecting another work object's result is not a request
    assert restarted.client.write_single_register(SEL_WOBJ, 2)
    assert restarted.read()[RES_STATUS] == 3 and restarted.read()[RES_WOBJ] == 2
    assert restarted.client.write_single_register(SEL_WOBJ, 0)
    assert restarted.read()[RES_WOBJ] == 1
    assert runs_started(daemon) == started
    restarted.close()


def test_a_restarted_daemon_has_a_new_session_and_ignores_the_old_requests(tmp_path):
    serve = ("--sim", "--state-dir", str(tmp_path / "state"), "--modbus-port", "0")
    daemon = DaemonProcess(tmp_path, *serve, name="first").start()
    plc = Plc(face_port(daemon))
    old = plc.wait(lambda r: r[STATE] == IDLE, timeout=30)
    assert plc.request(5, ABORT, 0)[ACK_CODE] == 0
    plc.close()
    assert daemon.stop() == 0
    daemon = DaemonProcess(tmp_path, *serve, name="second").start()
    try:
        plc = Plc(face_port(daemon))
        regs = plc.wait(lambda r: r[STATE] == IDLE, timeout=30)
        assert regs[SESSION] != old[SESSION] and regs[ACK_SEQ] == 0
        # the PLC repeats its old block, then its next request, with the old session
        assert plc.request(5, CAL, 1, session=old[SESSION])[ACK_CODE] == 3
        assert plc.request(6, CAL, 1, session=old[SESSION])[ACK_CODE] == 3
        assert plc.read()[STATE] == IDLE and runs_started(daemon) == 0
        assert plc.request(7, ABORT, 0, session=regs[SESSION])[ACK_CODE] == 0
        plc.close()
    finally:
        assert daemon.stop() == 0
    assert "session" in daemon.log


def sim_config(tmp_path, **changes):
    scene = default_scene()
    spec = scene.work_object_spec(id=1)
    mapping = {
        "robot": {"driver": "sim", "world": "cell"},
        "camera": {"driver": "sim", "world": "cell"},
        "work_objects": [{
            "id": 1, "name": spec.name,
            "nominal": pose_to_mapping(spec.nominal_base_T_wobj),
            "points": {p.role: {"name": p.name, "xyz": p.nominal_mm.tolist()}
                       for p in spec.points[:3]}}],
        "state_dir": str(tmp_path / "state"),
        "plc": {"port": 0, "unit": 3},
        **changes,
    }
    path = tmp_path / "wocfd.yaml"
    path.write_text(yaml.safe_dump(mapping))
    return path


def test_not_ready_allowlist_and_unit_id_from_the_config_file(tmp_path):
    block = {"driver": "sim", "world": "late", "scene": str(tmp_path / "arrives-later.yaml")}
    path = sim_config(tmp_path, robot=block, camera=dict(block),
                      server={"allow": ["127.0.0.1/32"]})
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        port = face_port(daemon)
        plc = Plc(port, unit=3)
        regs = plc.wait(lambda r: r[STATE] == NOTREADY, timeout=30)
        assert regs[FLAGS] & (NOTREADY_BIT | ROBOT_BIT | CAMERA_BIT) == \
            NOTREADY_BIT | ROBOT_BIT | CAMERA_BIT and not regs[FLAGS] & READY_BIT
        assert plc.request(1, CAL, 1)[ACK_CODE] == 5
        other_unit = Plc(port, unit=4)
        assert other_unit.client.read_holding_registers(0, 1) is None
        assert other_unit.client.last_except == 11   # gateway target failed to respond
        other_unit.close()
        assert Plc(port, unit=255).read()[VERSION] == 1
        plc.close()
        # a peer outside server.allow is closed without an answer
        with socket.create_connection(("127.0.0.1", port), timeout=5,
                                      source_address=("127.0.0.2", 0)) as sock:
            sock.sendall(bytes.fromhex("000100000006030300000001"))
            try:
                assert sock.recv(64) == b""
            except ConnectionResetError:
                pass
        assert "refused Modbus client 127.0.0.2" in daemon.log
        # the face's section is read at start: a reload keeps it and says so
        mapping = yaml.safe_load(path.read_text())
        path.write_text(yaml.safe_dump(dict(mapping, plc={"port": 0, "unit": 5})))
        daemon.signal(signal.SIGHUP)
        deadline = time.monotonic() + 20
        while "reloaded" not in daemon.log:
            assert time.monotonic() < deadline, daemon.log[-2000:]
            time.sleep(0.05)
        assert "plc changed; that takes a restart, keeping plc (as started)" in daemon.log
        assert Plc(port, unit=3).read()[VERSION] == 1
    finally:
        assert daemon.stop() == 0


@pytest.mark.parametrize("block, key", [
    ({"unit": 0}, "plc.unit"), ({"port": 70000}, "plc.port"), ({"bind": "cell"}, "plc.bind"),
    ({"speed": 1}, "plc.speed")])
def test_a_bad_plc_section_names_the_key(tmp_path, block, key):
    path = sim_config(tmp_path, plc=block)
    with pytest.raises(ConfigError) as err:
        parse_config(yaml.safe_load(Path(path).read_text()), str(path))
    assert err.value.key == key


def test_no_plc_section_is_no_face(tmp_path):
    path = sim_config(tmp_path)
    mapping = yaml.safe_load(Path(path).read_text())
    del mapping["plc"]
    assert parse_config(mapping, "x.yaml").plc is None
    assert parse_config(dict(mapping, plc={}), "x.yaml").plc.port == 502
    assert math.isclose(parse_config(dict(mapping, plc={}), "x.yaml").plc.unit, 1)


def test_the_faces_encoders_high_word_first_and_an_int32_that_does_not_fit():
    from wocfd.drivers.plc_modbus import INT32_INVALID, float32_words, int32_words, uint32_words
    assert float32_words(1.0) == [0x3F80, 0x0000]
    assert int32_words(-1.0, 1000.0) == [0xFFFF, 0xFC18]          # -1000
    assert i32(int32_words(1234.5678, 1000.0), 0) == 1234568
    for bad in (3e6, -3e6, math.nan, math.inf):
        assert i32(int32_words(bad, 1000.0), 0) == INT32_INVALID
    assert u32(uint32_words(2**32 + 5), 0) == 2**32 - 1


def test_a_face_whose_port_is_taken_is_left_out_and_the_command_port_runs_on(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        daemon = DaemonProcess(tmp_path, "--sim", "--state-dir", str(tmp_path / "state"),
                               "--modbus-port", str(port)).start()
        try:
            daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
            assert daemon.ask("PING").startswith("OK,PING")
            assert f"Modbus/TCP face not started on 127.0.0.1:{port}" in daemon.log
        finally:
            assert daemon.stop() == 0
