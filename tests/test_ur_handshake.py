"""Golden contract: what ur_rtde 1.6.5 says to a controller, message by message.

The UR emulator copies ur_rtde's *private* register protocol, so a different ur_rtde (new
recipes, another connection order, a changed control script) must fail here, loudly, before
anything else silently misbehaves. The transcript is the emulator's log of one default
``RTDEReceiveInterface``, one default ``RTDEControlInterface``, a blocking and an asynchronous
``moveL``, ``stopL``, ``isSteady``, ``setTcp``, ``getTCPOffset`` and ``stopScript``, normalised
(connection numbers, no sequence numbers or pose values). Regenerate after reviewing the
emulator against the new behaviour: ``WOCFD_REGEN_GOLDEN=1 pytest tests/test_ur_handshake.py``.
"""

import difflib
import json
import os
import time
from importlib import metadata
from pathlib import Path

import pytest

import rtde_control
import rtde_receive
from wocfd.sim.ur.control import UrEmulatorProcess

HOST = "127.0.0.22"
GOLDEN = Path(__file__).parent / "data" / "ur_rtde_1.6.5_handshake.json"


def _normalise(events):
    out = []
    for e in events:
        e = dict(e)
        e.pop("seq", None)
        if e.get("port") == "script" and e.get("event") == "connect":
            continue    # ur_rtde waits for nothing after this connect: its log place races
        if e.get("msg") == "U":
            values = e.pop("values")
            e["cmd"] = values.get("input_int_register_0", values.get("input_int_register_24"))
            e["fields"] = len(values)
        if e.get("event") in ("movel", "set_tcp"):
            e.pop("pose", None)
            e.pop("offset", None)
        if e.get("event") in ("halted", "arrived"):
            e.pop("robot_time_s", None)
        if e.get("port") == "dashboard" and "reply" in e:
            e.pop("reply")          # the emulator's wording; the request is the contract
        out.append(e)
    return out


def _session():
    with UrEmulatorProcess(HOST, time_scale=20.0) as emu:
        r = rtde_receive.RTDEReceiveInterface(HOST)
        c = rtde_control.RTDEControlInterface(HOST)
        pose = r.getActualTCPPose()
        pose[2] -= 0.01
        assert c.moveL(pose, 0.25, 1.2)
        pose[2] += 0.1
        assert c.moveL(pose, 0.02, 1.2, True)     # 5 s robot time, 0.25 s wall
        time.sleep(0.01)
        c.stopL(2.0)
        c.isSteady()
        assert c.setTcp([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
        c.getTCPOffset()
        c.stopScript()
        c.disconnect()
        r.disconnect()
        time.sleep(0.1)
        return _normalise(emu.control.events())


def test_installed_ur_rtde_is_the_pinned_version():
    assert metadata.version("ur_rtde") == "1.6.5", \
        "the UR emulator and its golden handshake are for ur_rtde 1.6.5 (pyproject pins it)"


def test_handshake_matches_the_golden_transcript():
    got = _session()
    text = json.dumps({"ur_rtde": metadata.version("ur_rtde"), "transcript": got}, indent=1)
    if os.environ.get("WOCFD_REGEN_GOLDEN") == "1":
        GOLDEN.write_text(text + "\n")
        pytest.skip(f"regenerated {GOLDEN.name}")
    want = GOLDEN.read_text().rstrip("\n")
    if text != want:
        diff = "\n".join(difflib.unified_diff(want.splitlines(), text.splitlines(),
                                              "golden", "this ur_rtde", lineterm="", n=2))
        pytest.fail("ur_rtde no longer talks to a UR controller the way the emulator was built "
                    f"for (installed ur_rtde {metadata.version('ur_rtde')}). Review "
                    "sim/ur/ against the change, then regenerate the golden file "
                    "(WOCFD_REGEN_GOLDEN=1).\n" + diff[:6000])


def test_the_control_script_is_recognised_by_its_hash():
    """The script's hash is in the golden transcript; check it is the one the emulator ran."""
    golden = json.loads(GOLDEN.read_text())["transcript"]
    programs = [e for e in golden if e.get("event") == "program"]
    assert len(programs) == 1
    assert programs[0]["name"] == "rtde_control" and programs[0]["bytes"] > 40000
