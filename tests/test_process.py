"""The one child-process helper of the tests, the sim cell and the UR emulator."""

import sys
import time

import pytest

from wocfd.sim.process import ChildProcess

SHADOW = "raise ImportError('the shadowing checkout, not the wocfd the parent runs')\n"

#: a child that ignores SIGTERM and says so
STUBBORN = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('up', flush=True); time.sleep(60)")


def test_a_module_child_imports_the_parents_wocfd_from_any_directory(tmp_path):
    (tmp_path / "wocfd").mkdir()
    (tmp_path / "wocfd" / "__init__.py").write_text(SHADOW)
    with ChildProcess.module("wocfd.sim.ur", "--help", cwd=str(tmp_path)) as child:
        assert child.proc.wait(30) == 0, child.stderr_text()
        assert "usage: python -m wocfd.sim.ur" in child.proc.stdout.read()


def test_a_child_that_exits_before_it_is_ready_fails_with_what_it_said():
    child = ChildProcess.module("wocfd.sim.ur", "--no-such-option")
    with pytest.raises(RuntimeError, match=r"(?s)exited with 2: .*unrecognized arguments"):
        child.wait_ready(lambda: False, 30.0, "UR emulator")
    assert not child.running()


def test_a_child_that_never_gets_ready_is_stopped_at_the_deadline():
    child = ChildProcess([sys.executable, "-c", "import time; time.sleep(60)"])
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="did not start within 0 s"):
        child.wait_ready(lambda: False, 0.2, "sleeper")
    assert time.monotonic() - t0 < 10.0 and not child.running()


def test_stop_kills_a_child_that_ignores_sigterm():
    child = ChildProcess([sys.executable, "-c", STUBBORN])
    child.wait_ready(lambda: child.proc.stdout.readline() == "up\n", 30.0, "stubborn child")
    t0 = time.monotonic()
    assert child.stop(timeout_s=0.3) == -9
    assert time.monotonic() - t0 < 5.0


def test_stop_lets_a_child_finish_on_sigterm_and_keeps_its_last_words():
    script = ("import signal, sys, time\n"
              "def bye(*_):\n    print('bye', flush=True); sys.exit(0)\n"
              "signal.signal(signal.SIGTERM, bye)\nprint('up', flush=True)\ntime.sleep(60)\n")
    child = ChildProcess([sys.executable, "-c", script])
    child.wait_ready(lambda: child.proc.stdout.readline() == "up\n", 30.0, "polite child")
    assert child.stop() == 0
    assert child.rest == "bye\n"
