"""Attack on claim 6: lmid up's default grouping, at most 4 processes of each kind, at least 8 robots each."""

import pytest

from agents.deployment.up import UpConfig, plan_processes


def _sizes(robots, per_process=None):
    specs = plan_processes(UpConfig(robots=robots, robots_per_process=per_process))
    return [len(s.argv[s.argv.index("--id") + 1].split(",")) for s in specs if s.name.startswith("robot-")]


@pytest.mark.parametrize("robots", [10, 13, 33, 34, 37])
def test_every_process_hosts_at_least_8(robots):
    sizes = _sizes(robots)
    assert len(sizes) <= 4 and min(sizes) >= 8, sizes  # 10 -> [8, 2]; 33 -> [9, 9, 9, 6]


def test_override():
    assert _sizes(100, 10) == [10] * 10
