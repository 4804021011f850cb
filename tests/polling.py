"""Waiting for a condition instead of sleeping a guessed time before an assertion."""

import time


def wait_for(condition, timeout_s: float = 5.0, what: str = "condition") -> None:
    """Poll ``condition()`` every 2 ms until it is true; fail the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what} not met within {timeout_s} s"
        time.sleep(0.002)
