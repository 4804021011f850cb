"""Shared pieces of the camera, stream and snapshot tests."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np

WIDTH, HEIGHT = 640, 480


class MovingSquare:
    """A stand-in world for the stream: a dark square on a light plate, moved by the test.

    ``render()`` reads the position under a lock, as a sim world reads its robot pose.
    """

    def __init__(self, x: int = 100, y: int = 120, side: int = 120, seed: int = 7):
        self._lock = threading.Lock()
        self._x, self.y, self.side = x, y, side
        self._rng = np.random.default_rng(seed)

    def move(self, x: int) -> None:
        with self._lock:
            self._x = int(x)

    def render(self) -> np.ndarray:
        with self._lock:
            x = self._x
            noise = self._rng.normal(0.0, 2.0, (HEIGHT, WIDTH))
        img = np.full((HEIGHT, WIDTH), 200.0)
        img[self.y:self.y + self.side, x:x + self.side] = 40.0
        img = cv2.GaussianBlur(img, (0, 0), 1.0) + noise
        return np.clip(img, 0, 255).astype(np.uint8)


def square_left_edge(image: np.ndarray, y: int, side: int) -> float:
    """Column (px, OpenCV convention) where the square's left edge crosses mid-grey, from the
    mean profile of the rows through the square; a square starting at column x gives x - 0.5."""
    profile = image[y + side // 4:y + 3 * side // 4].astype(float).mean(axis=0)
    mid = (profile.max() + profile.min()) / 2.0
    below = np.nonzero(profile < mid)[0]
    i = int(below[0])
    # linear interpolation between the last bright and the first dark column
    a, b = profile[i - 1], profile[i]
    return (i - 1) + (a - mid) / (a - b)


def run_cli(monkeypatch, argv, modules=("wocfd.cli.cameras", "wocfd.cli.snapshot")):
    """``wocfd.cli.main.main(argv)`` with only the camera subcommands registered, so these tests do
    not depend on other subcommand modules importing."""
    from wocfd.cli import main

    monkeypatch.setattr(main, "SUBCOMMAND_MODULES", list(modules))
    return main.main(list(argv))


def threads_left(prefixes: tuple[str, ...], within_s: float) -> list[str]:
    """Names of threads starting with ``prefixes`` still running after ``within_s`` seconds
    (empty as soon as none is): the leak check of the stream and camera tests."""
    deadline = time.monotonic() + within_s
    while True:
        stray = [t.name for t in threading.enumerate() if t.name.startswith(prefixes)]
        if not stray or time.monotonic() >= deadline:
            return stray
        time.sleep(0.05)
