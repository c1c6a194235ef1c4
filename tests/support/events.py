"""Valid event messages of a plant, from the Markov robot: what tests and benchmarks feed an estimator."""

from robot_sim import MarkovRobot


def events_from(plant, robot, rng, n, enabled=None, policy=0, start_seq=1, start_state=None):
    """`n` consecutive events of `robot` under the nominal π̃, as decoded event maps (seq from `start_seq`)."""
    sim = MarkovRobot(plant, plant.nominal_pi_tilde(), rng)
    if start_state is not None:
        sim.state = start_state
    if enabled is not None:
        sim.set_enabled(enabled)
    states, evs = sim.run(n)
    names, enames = plant.state_names, plant.event_names
    return [
        {
            "robot": robot,
            "seq": start_seq + k,
            "t": 0.0,
            "state": names[s],
            "event": enames[e],
            "next": names[plant.delta[s, e]],
            "policy": policy,
        }
        for k, (s, e) in enumerate(zip(states.tolist(), evs.tolist(), strict=True))
    ]


def columns_of(plant, events):
    """Event maps of one robot as the columns the estimator counts (each checked by the reference path)."""
    from protocol import messages
    from protocol.event_columns import EventColumns, event_rows

    rows = []
    for k in range(0, len(events), 10_000):  # payloads of a size the wire allows
        rows += event_rows(plant, messages.encode_array("event", events[k : k + 10_000]), events[0]["robot"])
    return EventColumns.of_rows(rows)


def ingest(core, events, trusted=False):
    """Count event maps of any robots, robot by robot in order of first appearance; the results by robot."""
    by_robot: dict[str, list] = {}
    for event in events:
        by_robot.setdefault(event["robot"], []).append(event)
    return {robot: core.ingest(robot, columns_of(core.plant, group), trusted) for robot, group in by_robot.items()}
