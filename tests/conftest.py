"""Shared fixtures: the reference plant, seeded generators, and a `ZenohBus` on an in-process zenoh peer."""

import numpy as np
import pytest
import zenoh

from agents.common.bus import ZenohBus
from protocol import Plant, load_plant


@pytest.fixture(scope="session")
def pioneer() -> Plant:
    return load_plant("pioneer-2at")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


@pytest.fixture
def bus():
    """A `ZenohBus` over a zenoh session of its own, listening nowhere: what the bus does, without a router."""
    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", "[]")
    with zenoh.open(config) as session:
        bus = ZenohBus(session)
        try:
            yield bus
        finally:
            bus.close()
