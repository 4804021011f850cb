"""What the driver tests against an in-process emulator share."""

import numpy as np
import pytest


def offset(pose, dx=0.0, dy=0.0, dz=0.0):
    """``pose`` translated by (dx, dy, dz) mm in the base frame."""
    out = np.array(pose, dtype=float)
    out[:3, 3] += (dx, dy, dz)
    return out


def emulator_fixture(start):
    """A fixture running ``start(world)`` (an emulator handle with ``close()``) for one test."""
    @pytest.fixture
    def emulator(world):
        emu = start(world)
        yield emu
        emu.close()
    return emulator


def robot_fixture(robot_for):
    """A fixture connecting ``robot_for(emulator)`` for one test."""
    @pytest.fixture
    def robot(emulator):
        r = robot_for(emulator)
        r.connect()
        yield r
        r.close()
    return robot
