import configparser
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from wocfd.cli.main import build_parser
from wocfd.config import DEFAULT_PATH, DEFAULT_STATE_DIR
from cli_helpers import installed_wocfd

SYSTEMD = Path(__file__).resolve().parents[1] / "systemd"
UNIT = SYSTEMD / "wocfd.service"
SYSUSERS = SYSTEMD / "wocfd.sysusers"
SLICE = SYSTEMD / "wocfd.slice"


def unit_sections():
    parser = configparser.ConfigParser(strict=False, interpolation=None,
                                       dict_type=dict, empty_lines_in_values=False)
    parser.optionxform = str
    # repeated keys (DeviceAllow=) would clash in configparser: keep the last, check text too
    parser.read_string(UNIT.read_text())
    return parser


def test_the_unit_asks_for_what_the_daemon_does():
    service = unit_sections()["Service"]
    assert service["Type"] == "notify"
    assert service["NotifyAccess"] == "main"
    assert service["Restart"] == "on-failure"
    assert service["RestartPreventExitStatus"] == "78"
    assert service["ExecReload"] == "/bin/kill -HUP $MAINPID"
    assert re.fullmatch(r"\d+s", service["WatchdogSec"])
    assert service["KillMode"] == "mixed"  # the daemon stops its device worker itself
    assert service["User"] == service["Group"] == "wocfd"
    assert set(service["SupplementaryGroups"].split()) == {"video", "dialout"}
    assert service["StateDirectory"] == Path(DEFAULT_STATE_DIR).name
    assert service["ConfigurationDirectory"] == Path(DEFAULT_PATH).parent.name
    text = UNIT.read_text()
    for directive in ("ProtectSystem=strict", "NoNewPrivileges=yes", "DevicePolicy=closed",
                      "DeviceAllow=char-video4linux rw", "IPAddressDeny=any",
                      "CapabilityBoundingSet=\n", "PrivateTmp=yes", "ProtectHome=yes"):
        assert directive in text
    assert "PrivateDevices=yes" not in text  # it would hide the camera and serial ports


def test_execstart_is_a_valid_wocfd_command_line():
    argv = shlex.split(unit_sections()["Service"]["ExecStart"])
    assert argv[0] == "/usr/bin/wocfd"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "serve" and args.config == DEFAULT_PATH


def test_the_stop_timeout_leaves_room_for_the_abort():
    from wocfd.daemon import STOP_TIMEOUT_S, WORKER_EXIT_S
    service = unit_sections()["Service"]
    assert float(service["TimeoutStopSec"].rstrip("s")) > STOP_TIMEOUT_S + WORKER_EXIT_S


def test_the_daemon_runs_in_a_top_level_slice_that_outweighs_a_users_programs():
    assert unit_sections()["Service"]["Slice"] == SLICE.name
    parser = configparser.ConfigParser(interpolation=None)
    parser.optionxform = str
    parser.read_string(SLICE.read_text())
    assert "-" not in SLICE.stem  # no dash: a child of the root slice, beside user.slice
    # user.slice and system.slice have systemd's default weight, 100
    assert int(parser["Slice"]["CPUWeight"]) >= 1000


def installed_unit(tmp_path):
    """The unit with ExecStart pointing at this checkout's wocfd (verify wants an executable),
    and its slice beside it."""
    wocfd = installed_wocfd()
    path = tmp_path / "wocfd.service"
    path.write_text(UNIT.read_text().replace("/usr/bin/wocfd", wocfd))
    (tmp_path / SLICE.name).write_text(SLICE.read_text())
    return path


needs_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze is not installed")


@needs_analyze
def test_systemd_analyze_verify_passes_without_a_warning(tmp_path):
    unit = installed_unit(tmp_path)
    result = subprocess.run(["systemd-analyze", "verify", str(unit), str(tmp_path / SLICE.name)],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)
    # verify exits 0 even for unknown keys and bad values: its warnings are the failures
    assert result.returncode == 0 and result.stderr.strip() == "", result.stderr


@needs_analyze
def test_systemd_analyze_security_exposure_is_low(tmp_path):
    result = subprocess.run(["systemd-analyze", "security", "--offline=yes",
                             str(installed_unit(tmp_path))], capture_output=True, text=True,
                            timeout=60, cwd=tmp_path)
    match = re.search(r"Overall exposure level for wocfd\.service: ([0-9.]+)", result.stdout)
    if match is None and "--offline" in result.stderr:
        pytest.skip("this systemd-analyze has no --offline")
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= 4.0


def test_sysusers_declares_the_user_and_its_groups():
    lines = [line.split() for line in SYSUSERS.read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    assert lines[0][:3] == ["u", "wocfd", "-"] and lines[0][-1] == DEFAULT_STATE_DIR
    assert ["m", "wocfd", "video"] in lines and ["m", "wocfd", "dialout"] in lines


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None,
                    reason="systemd-sysusers is not installed")
def test_systemd_sysusers_accepts_the_file(tmp_path):
    result = subprocess.run(["systemd-sysusers", "--dry-run", str(SYSUSERS)],
                            capture_output=True, text=True, timeout=60)
    if "--dry-run" in result.stderr and "unrecognized" in result.stderr:
        pytest.skip("this systemd-sysusers has no --dry-run")
    assert result.returncode == 0, result.stderr
    assert "Failed" not in result.stderr and "ignoring" not in result.stderr
