"""The OPC UA face of ``wocfd serve``, driven by asyncua's client as an MES would
(docs/opcua.md)."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from asyncua import Client, ua
from daemonproc import DaemonProcess
from wocfd.config import parse_config, pose_to_mapping
from wocfd.errors import ConfigError
from wocfd.faces import check_password, hash_password
from wocfd.sim.scene import default_scene

NAMESPACE = "urn:wocfd:opcua:machinevision"
FACE = re.compile(r"OPC UA face on 127\.0\.0\.1:(\d+)")


def endpoint(daemon: DaemonProcess) -> str:
    deadline = time.monotonic() + 20
    while not (match := FACE.search(daemon.log)):
        assert time.monotonic() < deadline, daemon.log[-2000:]
        time.sleep(0.05)
    return f"opc.tcp://127.0.0.1:{match.group(1)}/wocfd/"


class Cell:
    """Nodes of the address space, found by browse path from the Objects folder."""

    def __init__(self, client: Client, idx: int):
        self.client, self.idx = client, idx

    async def node(self, *path: str):
        return await self.client.nodes.objects.get_child([f"{self.idx}:{p}" for p in path])

    async def read(self, *path: str):
        return await (await self.node(*path)).read_value()

    async def wait(self, path: tuple[str, ...], predicate, timeout: float = 120.0):
        deadline = time.monotonic() + timeout
        while True:
            value = await self.read(*path)
            if predicate(value):
                return value
            assert time.monotonic() < deadline, f"{path} stayed {value!r}"
            await asyncio.sleep(0.05)

    async def call(self, method: str, *args):
        auto = await self.node("VisionSystem", "VisionStateMachine", "AutomaticModeStateMachine")
        return await auto.call_method(f"{self.idx}:{method}", *args)


async def connect(url: str, user: str | None = None, password: str | None = None) -> Client:
    client = Client(url, timeout=10)
    if user is not None:
        client.set_user(user)
        client.set_password(password)
    await client.connect()
    return client


async def session(url, user=None, password=None) -> tuple[Client, Cell]:
    client = await connect(url, user, password)
    return client, Cell(client, await client.get_namespace_index(NAMESPACE))


STATE = ("VisionSystem", "Status", "State")
TOP = ("VisionSystem", "VisionStateMachine", "CurrentState")
AUTO = ("VisionSystem", "VisionStateMachine", "AutomaticModeStateMachine", "CurrentState")


class Changes:
    """A subscription handler: every value a monitored variable took."""

    def __init__(self):
        self.values: list = []

    def datachange_notification(self, node, value, data):
        self.values.append(value.Text if isinstance(value, ua.LocalizedText) else value)


#: the faces are under test, not the acceptance gates: the default scene's runs with a cached
#: camera calibration come close to the default 0.3 mm (tests/test_calibration*.py test them)
LOOSE_GATES = {"accept": {"max_uncertainty_mm": 1.0, "max_uncertainty_deg": 0.5}}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """One simulated cell with the OPC UA face (user sim, password sim), shared in order."""
    workdir = tmp_path_factory.mktemp("opcua-cell")
    path = workdir / "wocfd.yaml"
    path.write_text(yaml.safe_dump(config_mapping(
        workdir, calibration=LOOSE_GATES, opcua={"users": {"sim": hash_password("sim")}})))
    daemon = DaemonProcess(workdir, "--config", str(path), "--opcua-port", "0").start()
    url = endpoint(daemon)
    yield daemon, url
    assert daemon.stop() == 0
    assert "Traceback" not in daemon.log


def test_browse_the_vision_system_and_anonymous_calls_are_refused(cell):
    daemon, url = cell

    async def main():
        client, c = await session(url)
        try:
            await c.wait(STATE, lambda s: s == "IDLE", timeout=30)
            system = await c.node("VisionSystem")
            names = {(await n.read_browse_name()).Name for n in await system.get_children()}
            assert {"VisionStateMachine", "Status", "ResultManagement"} <= names
            assert (await c.read(*TOP)).Text == "Operational"
            assert await c.read(*TOP, "Number") == 4
            assert (await c.read(*AUTO)).Text == "Ready"
            assert await c.read(*AUTO, "Number") == 6
            results = await c.node("VisionSystem", "ResultManagement", "Results")
            assert [(await n.read_browse_name()).Name for n in await results.get_children()] \
                == ["WorkObject1"]
            assert await c.read("VisionSystem", "ResultManagement", "Results", "WorkObject1",
                                "ResultState") == "no result"
            with pytest.raises(ua.UaStatusCodeError) as err:
                await c.call("StartCalibration", ua.Variant(1, ua.VariantType.UInt16), True)
            assert err.value.code == ua.StatusCodes.BadUserAccessDenied
            with pytest.raises(ua.UaStatusCodeError):
                await c.call("Abort")
            with pytest.raises(ua.UaStatusCodeError):  # nobody writes
                await (await c.node(*STATE)).write_value("BUSY")
        finally:
            await client.disconnect()
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await connect(url, "sim", "wrong")

    asyncio.run(main())
    assert daemon.ask("STATUS") == "OK,STATUS,IDLE"
    assert "work object 1 started" not in daemon.log


def test_the_example_client_calibrates_and_prints_the_frame(cell):
    daemon, url = cell
    script = Path(__file__).resolve().parents[1] / "examples" / "opcua_calibrate.py"
    run = subprocess.run([sys.executable, str(script), url, "--user", "sim", "--password",
                          "sim", "--full"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "state: SingleExecution" in run.stdout and "frame base_T_wobj: x " in run.stdout
    xyz = [float(v) for v in daemon.ask("RESULT,1").split(",")[3:6]]
    assert f"x {xyz[0]:.3f} y {xyz[1]:.3f} z {xyz[2]:.3f} mm" in run.stdout
    bad = subprocess.run([sys.executable, str(script), url, "--user", "sim", "--password",
                          "sim", "--wobj", "7"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "03,no work object 7" in bad.stderr


def test_calibrate_verify_and_abort_through_methods_and_watch_the_states(cell):
    daemon, url = cell
    wobj = ("VisionSystem", "ResultManagement", "Results", "WorkObject1")
    u16 = ua.VariantType.UInt16

    async def main():
        client, c = await session(url, "sim", "sim")
        try:
            top, auto = Changes(), Changes()
            sub = await client.create_subscription(20, top)
            await sub.subscribe_data_change(await c.node(*TOP))
            sub2 = await client.create_subscription(20, auto)
            await sub2.subscribe_data_change(await c.node(*AUTO))
            job = await c.call("StartCalibration", ua.Variant(1, u16), False)
            assert job.startswith("20")  # the run id: UTC date, time, verb, work object
            with pytest.raises(ua.UaStatusCodeError) as err:  # one run at a time
                await c.call("StartVerification", ua.Variant(1, u16))
            assert err.value.code == ua.StatusCodes.BadInvalidState
            assert (await c.read("VisionSystem", "Status", "LastError")).startswith("04,busy")
            assert (await c.read(*AUTO)).Text == "SingleExecution"
            await c.wait(("VisionSystem", "Status", "Progress"), lambda p: p > 0)
            assert await c.wait(STATE, lambda s: s != "BUSY") == "DONE", daemon.log[-3000:]
            await c.wait(AUTO, lambda s: s.Text == "Ready")
            await asyncio.sleep(0.3)
            assert "SingleExecution" in auto.values and auto.values[-1] == "Ready"
            assert set(top.values) == {"Operational"}
            assert await c.read("VisionSystem", "Status", "JobId") == job
            frame = await c.read(*wobj, "Frame")
            assert await c.read(*wobj, "ResultState") == "OK"
            assert await c.read(*wobj, "ResultId") == job
            uncertainty = await c.read(*wobj, "Uncertainty")
            residual = await c.read(*wobj, "Residual")
            created = await c.read(*wobj, "CreationTime")

            job = await c.call("StartVerification", ua.Variant(1, u16))
            assert await c.wait(STATE, lambda s: s != "BUSY") == "DONE"
            await c.wait((*wobj, "Verdict"), lambda v: v != "")
            verdict = await c.read(*wobj, "Verdict")
            drift = await c.read(*wobj, "Drift"), await c.read(*wobj, "DriftAngle")

            with pytest.raises(ua.UaStatusCodeError) as err:
                await c.call("StartCalibration", ua.Variant(7, u16), False)
            assert err.value.code == ua.StatusCodes.BadInvalidArgument
            await c.call("StartCalibration", ua.Variant(1, u16), False)
            await c.wait(("VisionSystem", "Status", "Progress"), lambda p: p > 0)
            await c.call("Abort")
            assert await c.wait(STATE, lambda s: s != "BUSY", timeout=30) == "ERROR"
            assert await c.read("VisionSystem", "Status", "ErrorCode") == "12"
            return frame, uncertainty, residual, created, verdict, drift
        finally:
            await client.disconnect()

    frame, uncertainty, residual, created, verdict, drift = asyncio.run(main())
    expected = [float(v) for v in daemon.ask("RESULT,1").split(",")[3:]]
    assert np.allclose(frame[:3], expected[:3], atol=1e-3)
    assert np.allclose(frame[3:], expected[3:], atol=1e-4)
    assert 0.0 < uncertainty < 1.0 and 0.0 <= residual < uncertainty
    assert abs(created.timestamp() - time.time()) < 300
    assert verdict == "PASS" and 0.0 <= drift[0] < 0.5 and 0.0 <= drift[1] < 0.1
    assert daemon.ask("STATUS") == "OK,STATUS,ERROR,CAL,1,12"


def config_mapping(tmp_path, **changes) -> dict:
    spec = default_scene().work_object_spec(id=1)
    return {
        "robot": {"driver": "sim", "world": "cell"}, "camera": {"driver": "sim", "world": "cell"},
        "work_objects": [{"id": 1, "name": spec.name,
                          "nominal": pose_to_mapping(spec.nominal_base_T_wobj),
                          "points": {p.role: {"name": p.name, "xyz": p.nominal_mm.tolist()}
                                     for p in spec.points[:3]}}],
        "state_dir": str(tmp_path / "state"),
        **changes,
    }


def test_preoperational_until_the_devices_come_then_operational_and_error_when_lost(tmp_path):
    scene_file = tmp_path / "arrives-later.yaml"
    block = {"driver": "sim", "world": "late", "scene": str(scene_file)}
    users = {"mes": hash_password("secret", iterations=1000)}
    mapping = config_mapping(tmp_path, robot=block, camera=dict(block),
                             opcua={"port": 0, "users": users})
    path = tmp_path / "wocfd.yaml"
    path.write_text(yaml.safe_dump(mapping))
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        url = endpoint(daemon)

        async def main():
            client, c = await session(url, "mes", "secret")
            try:
                assert (await c.read(*TOP)).Text == "Preoperational"
                assert await c.read(*TOP, "Number") == 1
                assert await c.read("VisionSystem", "Status", "NotReady") == "robot+camera"
                with pytest.raises(ua.UaStatusCodeError) as err:
                    await c.call("StartCalibration", ua.Variant(1, ua.VariantType.UInt16), False)
                assert err.value.code == ua.StatusCodes.BadResourceUnavailable
                assert (await c.read("VisionSystem", "Status", "LastError")).startswith("05,")
                seen = Changes()
                sub = await client.create_subscription(20, seen)
                await sub.subscribe_data_change(await c.node(*TOP))
                scene_file.write_text(Path(default_scene().source).read_text())
                await c.wait(TOP, lambda s: s.Text == "Operational", timeout=60)
                assert (await c.read(*AUTO)).Text == "Ready"
                os.kill(daemon.worker_pid, signal.SIGKILL)   # robot and camera lost
                await c.wait(TOP, lambda s: s.Text == "Error", timeout=30)
                assert await c.read(*TOP, "Number") == 3
                await c.wait(TOP, lambda s: s.Text == "Operational", timeout=60)  # retried
                await asyncio.sleep(0.2)
                assert seen.values[:1] == ["Preoperational"]
                assert "Error" in seen.values and seen.values[-1] == "Operational"
            finally:
                await client.disconnect()

        asyncio.run(main())
    finally:
        assert daemon.stop() == 0


def test_opcua_users_hold_hashes_not_passwords(tmp_path):
    digest = hash_password("secret", iterations=1000)
    assert check_password("secret", digest) and not check_password("Secret", digest)
    assert parse_config(config_mapping(tmp_path), "x.yaml").opcua is None
    config = parse_config(config_mapping(tmp_path, opcua={"users": {"mes": digest}}), "x.yaml")
    assert config.opcua.port == 4840 and config.opcua.bind == "127.0.0.1"
    with pytest.raises(ConfigError) as err:
        parse_config(config_mapping(tmp_path, opcua={"users": {"mes": "secret"}}), "x.yaml")
    assert err.value.key == "opcua.users" and "hash" in str(err.value)


def test_wocfd_states_map_onto_the_vision_state_machine():
    from wocfd.drivers.opcua_face import vision_states
    assert vision_states("NOTREADY", was_ready=False) == (1, 0)   # Preoperational
    assert vision_states("NOTREADY", was_ready=True) == (3, 0)    # Error
    for state in ("IDLE", "DONE", "ERROR"):
        assert vision_states(state, was_ready=True) == (4, 6)     # Operational, Ready
    assert vision_states("BUSY", was_ready=True) == (4, 7)        # SingleExecution
