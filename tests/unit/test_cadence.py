"""The cadence of Π̃ and the status (`estimator.cadence`): at most once per interval per robot, at most
`per_s` per second over the shard, every robot in its turn."""

from estimator.cadence import RestCadence


def test_a_robots_first_rest_goes_at_once_and_the_next_one_interval_later():
    cadence = RestCadence(interval_s=1.0, per_s=100.0, burst=10)
    cadence.stale("r1")
    assert cadence.due(0.0) == ["r1"]
    cadence.stale("r1")
    assert cadence.due(0.5) == [] and cadence.due(0.999) == []
    assert cadence.due(1.0) == ["r1"] and cadence.next_due_s() is None


def test_the_budget_bounds_rests_per_second_and_every_robot_gets_its_turn():
    cadence = RestCadence(interval_s=1.0, per_s=50.0, burst=20)
    robots = [f"r{k}" for k in range(1000)]
    sent: list[str] = []
    now = 0.0
    for _ in range(2000):  # 20 s in ticks of 10 ms, every robot with news at every tick
        for robot in robots:
            cadence.stale(robot)
        sent += cadence.due(now)
        now += 0.01
    assert len(sent) <= 20 + 50 * 20
    assert len(sent) >= 50 * 20 - 1 and len(set(sent)) == len(robots)  # round robin: each one in 20 s
    assert sent[:1000] == robots  # in the order they went stale


def test_a_robot_with_news_not_yet_published_waits_and_take_all_empties_the_queue():
    cadence = RestCadence()
    cadence.stale("r1")
    cadence.stale("r2")
    assert cadence.due(0.0, skip={"r1": None}) == ["r2"]
    assert cadence.take_all() == ["r1"] and cadence.due(5.0) == []
