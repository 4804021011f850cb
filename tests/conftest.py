"""Shared fixtures: every test starts with an empty registry of simulated worlds; ``world`` is a
fresh world of the default scene (what the emulator tests move)."""

import pytest

from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld, clear_worlds


@pytest.fixture(autouse=True)
def _clear_sim_worlds():
    clear_worlds()
    yield
    clear_worlds()


def pytest_addoption(parser):
    parser.addoption("--regen-golden", action="store_true", default=False,
                     help="rewrite tests/data/protocol/*.txt with the replies the command port "
                          "gives now (test_protocol_golden.py); review the diff")


@pytest.fixture
def world():
    return SimWorld(default_scene())
