"""Shared fixtures: the reference plant and seeded generators."""

import numpy as np
import pytest

from protocol import Plant, load_plant


@pytest.fixture(scope="session")
def pioneer() -> Plant:
    return load_plant("pioneer-2at")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)
