"""``wocfd calibrate`` and friends on the command line (issue 11, items 3 and 17)."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from wocfd.sim import cell

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCENE = str(Path(__file__).parent / "data" / "paper-table2.yaml")


def modbus_cell_config(tmp_path, host, port, stream_port):
    config = yaml.safe_load((EXAMPLES / "modbus-sim-cell.yaml").read_text())
    config["robot"].update(host=host, port=port)
    config["camera"]["url"] = f"http://{host}:{stream_port}/stream.mjpg"
    config["state_dir"] = str(tmp_path / "state")
    path = tmp_path / "modbus-sim-cell.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def command_code(host, port):
    """CMD_CODE in the controller's command block: what wocfd wrote last (docs/modbus.md)."""
    from pymodbus.client import ModbusTcpClient
    client = ModbusTcpClient(host, port=port, timeout=2)
    assert client.connect()
    try:
        return client.read_holding_registers(0, count=1).registers[0]
    finally:
        client.close()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupting_calibrate_on_a_cell_stops_the_robot_first(tmp_path, sig, code):
    host, port, stream_port = "127.0.0.36", 18036, 18037
    path = modbus_cell_config(tmp_path, host, port, stream_port)
    with cell.SimCellProcess("modbus", "--scene", SCENE, "--host", host, "--port", str(port),
                             "--stream-port", str(stream_port)):
        proc = subprocess.Popen([sys.executable, "-m", "wocfd", "calibrate", "--config",
                                 str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        first = proc.stderr.readline()            # the first state change: moves follow
        assert "->" in first, first + proc.stderr.read()
        deadline = time.monotonic() + 10
        while command_code(host, port) != 1 and time.monotonic() < deadline:
            time.sleep(0.05)                      # until wocfd has sent its first move
        assert command_code(host, port) == 1, "not moving when interrupted"
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        stopped = command_code(host, port)
    assert proc.returncode == code, err
    assert stopped == 2, f"no STOP reached the controller: {err}"
    assert "robot stopped" in err, err


def test_calibrate_sim_refuses_a_work_object_the_scene_does_not_have():
    proc = subprocess.run([sys.executable, "-m", "wocfd", "calibrate", "--sim",
                           "--work-object", "2"], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "--work-object" in proc.stderr, proc.stderr


def _free_port(host="127.0.0.1"):
    import socket
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def test_serve_on_a_port_in_use_suggests_another_port(tmp_path):
    import socket
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "wocfd", "serve", "--sim", "--bind",
                               "127.0.0.1", "--port", str(port)], capture_output=True,
                              text=True, timeout=60)
    assert proc.returncode == 1 and "--port" in proc.stderr, proc.stderr


@pytest.mark.parametrize("driver, kind", [("ur_rtde", "ur"), ("modbus", "modbus"),
                                          ("itri7a6", "itri7a6")])
def test_a_refused_controller_on_loopback_suggests_the_sim_cell(driver, kind):
    from wocfd.errors import ConnectionLostError
    from wocfd.plugins import ROBOT_GROUP, create_plugin
    port = _free_port()
    options = {"ur_rtde": {"host": "127.0.0.1"},
               "modbus": {"host": "127.0.0.1", "port": port},
               "itri7a6": {"url": f"socket://127.0.0.1:{port}", "timeout_s": 0.3}}[driver]
    robot = create_plugin(ROBOT_GROUP, {"driver": driver, **options}, file="t", key="robot")
    with pytest.raises(ConnectionLostError, match=f"wocfd sim-cell {kind}"):
        robot.connect()


def test_a_refused_stream_does_not_claim_it_waited_the_whole_timeout():
    from wocfd.drivers.stream import StreamCamera
    from wocfd.errors import DriverInitializationError
    camera = StreamCamera(url=f"http://127.0.0.1:{_free_port()}/stream.mjpg",
                          open_timeout_s=5.0)
    t0 = time.monotonic()
    with pytest.raises(DriverInitializationError) as info:
        camera.open()
    if time.monotonic() - t0 < 4.0:
        assert "within 5 s" not in str(info.value), info.value


def test_pyproject_lists_every_package_and_a_plain_license():
    """The first ``make`` printed ~110 lines of setuptools warnings: the license as a TOML
    table, and wocfd.sim.scenes (data only) missing from ``packages``."""
    import tomllib
    root = Path(__file__).resolve().parents[1]
    meta = tomllib.loads((root / "pyproject.toml").read_text())
    assert isinstance(meta["project"]["license"], str)
    tool = meta["tool"]["setuptools"]
    dirs = {"wocfd": root / "wocfd", **{k: root / v for k, v in tool["package-dir"].items()}}
    found = set()
    for name, base in dirs.items():
        for sub in [base, *[p for p in base.rglob("*") if p.is_dir()]]:
            if "__pycache__" in sub.parts or not any(f.is_file() for f in sub.iterdir()):
                continue
            found.add(".".join([name, *sub.relative_to(base).parts]))
    assert found <= set(tool["packages"]), sorted(found - set(tool["packages"]))
