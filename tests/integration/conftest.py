"""Fixtures of the multi-process tests."""

import pytest

from tests.integration.processes import Agents


@pytest.fixture
def agents(tmp_path):
    running = Agents(tmp_path)
    yield running
    print(running.stop_all())
    for log in sorted(tmp_path.glob("*.log")):  # shown by pytest when the test failed
        print(f"--- {log.name}\n{log.read_text(errors='replace')[-3000:]}")
