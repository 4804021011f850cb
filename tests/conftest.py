"""Shared fixtures: every test starts with an empty registry of simulated worlds."""

import pytest

from wocfd.sim.world import clear_worlds


@pytest.fixture(autouse=True)
def _clear_sim_worlds():
    clear_worlds()
    yield
    clear_worlds()


def pytest_addoption(parser):
    parser.addoption("--regen-golden", action="store_true", default=False,
                     help="rewrite tests/data/protocol/*.txt with the replies the command port "
                          "gives now (test_protocol_golden.py); review the diff")
