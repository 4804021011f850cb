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
