"""The tick's array path (`estimator.lane`) against the per-robot path, bit for bit.

Two cores take the same ticks: one by `EstimatorCore.ingest_tick` (the lane, with the per-robot path
for what the lane leaves), one robot by robot by `EstimatorCore.ingest`. Over random batchings (0 to 6
events per robot per tick), plain robots, robots whose plant drifts halfway (so that drift alarms
fire), robots under a policy that disables events from the start or from halfway (a new version mid
stream), and robots whose events come late, twice, or with holes that a replay fills, every tick's
alarms and news are the same, and so are the whole state (what a checkpoint holds), every column of
the stopping rules and drift detectors, and the estimate batches built from them."""

import dataclasses

import numpy as np
import pytest

import estimator.service as service
from estimator.service import EstimatorCore
from protocol.event_columns import EventColumns
from robot_sim import MarkovRobot

ROBOTS = 25
EVENTS = 4000
DISABLED = [("q2", "i")]


def _stream(plant, rng, kind, n):
    """(columns of `n` events, the seq where policy 2 starts or None) of one robot of this kind."""
    mask = np.zeros(plant.delta.shape, dtype=bool)
    mask[plant.state_index["q2"], plant.event_index["i"]] = True
    nominal = plant.nominal_pi_tilde()
    half = n // 2
    policy = np.zeros(n, dtype=np.int64)
    start = None
    if kind == 1:  # drift: the second half under another row mix in every state
        moved = np.where(plant.defined, np.roll(nominal, 1, axis=1) + 0.05, 0.0)
        moved = moved / moved.sum(axis=1, keepdims=True) * (1.0 - plant.theta)[:, None]
        first = MarkovRobot(plant, nominal, rng).run(half)
        sim = MarkovRobot(plant, moved, rng)
        sim.state = int(plant.delta[first[0][-1], first[1][-1]])
        second = sim.run(n - half)
        states, events = np.concatenate([first[0], second[0]]), np.concatenate([first[1], second[1]])
    elif kind in (2, 3):
        sim = MarkovRobot(plant, nominal, rng)
        if kind == 2:
            sim.set_enabled(~mask)
            states, events = sim.run(n)
            policy[:] = 1
        else:
            first = sim.run(half)
            sim.set_enabled(~mask)
            second = sim.run(n - half)
            states, events = np.concatenate([first[0], second[0]]), np.concatenate([first[1], second[1]])
            policy[half:] = 2
            start = half + 1
    else:
        states, events = MarkovRobot(plant, nominal, rng).run(n)
    seq = np.arange(1, n + 1, dtype=np.int64)
    return EventColumns(seq, states.astype(np.int64), events.astype(np.int64), policy), start


def _deliveries(rng, kind, n):
    """Per tick, the seqs (1-based) a robot's live events bring: in order, or (kind 4) with chunks
    swapped, repeated, or left out (a replay brings those later)."""
    ticks, at = [], 1
    while at <= n:
        size = int(rng.integers(0, 7))
        ticks.append(list(range(at, min(n, at + size - 1) + 1)))
        at += size
    if kind == 4:
        for k in range(0, len(ticks) - 1, 5):
            ticks[k], ticks[k + 1] = ticks[k + 1], ticks[k]  # late
        for k in range(2, len(ticks), 7):
            ticks[k] = ticks[k] + ticks[k][:1]  # one twice
        for k in range(3, len(ticks), 11):
            ticks[k] = []  # lost on the way: the replay below brings them
    return ticks


def _pick(columns, seqs):
    index = np.array(seqs, dtype=np.int64) - 1
    return EventColumns(*(c[index] for c in columns))


def _same_columns(a, b, robots):
    for robot in robots:
        x, y = a.robots[robot], b.robots[robot]
        for name in ("total", "current"):
            assert np.array_equal(getattr(x, name), getattr(y, name)), (robot, name)
        for name in ("visits", "gaussian_met_at", "row_met_at", "imbalance"):
            assert np.array_equal(getattr(x.monitor, name), getattr(y.monitor, name)), (robot, name)
        assert (x.monitor.n_events, x.monitor.pf_met_at) == (y.monitor.n_events, y.monitor.pf_met_at), robot
        dx, dy = x.drift, y.drift
        assert np.array_equal(dx.open_len, dy.open_len), robot
        for q in range(len(dx.open_len)):
            assert bytes(dx.open_events[q, : dx.open_len[q]]) == bytes(dy.open_events[q, : dy.open_len[q]])
        assert (dx.seen, dx.tests, dx.windows, dx.totals, dx.visits, dx.segments) == (
            dy.seen, dy.tests, dy.windows, dy.totals, dy.visits, dy.segments,
        ), robot  # fmt: skip
        assert [bytes(c) for c in dx.chunks] == [bytes(c) for c in dy.chunks], robot
        assert (x.sequence.last_seq, x.sequence.head_seq, x.sequence.held) == (
            y.sequence.last_seq, y.sequence.head_seq, y.sequence.held,
        ), robot  # fmt: skip


def _replay(streams, robots, *cores, last=None):
    """The robots that lost events are replayed from the log, up to their head (or to `last`)."""
    for robot in robots:
        track = cores[-1].robots[robot]
        if track.sequence.behind or (last is not None and track.last_seq < last):
            columns, _ = streams[robot]
            head = last or max(track.sequence.head_seq, max(track.sequence.held, default=0))
            page = _pick(columns, list(range(track.last_seq + 1, head + 1)))
            for core in cores:
                core.ingest(robot, page, trusted=True)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_lane_gives_the_per_robot_state_bit_for_bit(pioneer, seed, monkeypatch):
    rng = np.random.default_rng(seed)
    robots = [f"r{k}" for k in range(ROBOTS)]
    kinds = {r: k % 5 for k, r in enumerate(robots)}
    streams = {r: _stream(pioneer, rng, kinds[r], EVENTS) for r in robots}
    deliveries = {r: _deliveries(rng, kinds[r], EVENTS) for r in robots}
    lane_core, robot_core = EstimatorCore(pioneer), EstimatorCore(pioneer)
    for core in (lane_core, robot_core):
        for robot in robots:
            core.track(robot)
            if kinds[robot] == 2:
                core.note_policy(robot, 1, DISABLED)
    laned = []
    real_count = service.count
    monkeypatch.setattr(service, "count", lambda *a: (laned.append(int(a[3].sizes.sum())), real_count(*a))[1])
    alarms = 0
    for t in range(max(map(len, deliveries.values()))):
        items = []
        for robot in robots:
            ticks = deliveries[robot]
            if t < len(ticks) and ticks[t]:
                columns, start = streams[robot]
                if start is not None and start in ticks[t] and 2 not in lane_core.policies.get(robot, {}):
                    for core in (lane_core, robot_core):  # policy 2 is known when its first event comes
                        core.note_policy(robot, 2, DISABLED)
                items.append((robot, _pick(columns, ticks[t])))
        got = lane_core.ingest_tick(items)
        want = {}
        for robot, events in items:
            result = robot_core.ingest(robot, events)
            if result.refused or result.repeats or result.gaps or result.alarms or result.behind:
                want[robot] = result
        assert got.keys() == want.keys(), t
        for robot in got:
            g, w = got[robot], want[robot]
            assert (g.alarms, g.behind, g.repeats, [str(x) for x in g.refused]) == (
                w.alarms, w.behind, w.repeats, [str(x) for x in w.refused],
            ), (t, robot)  # fmt: skip
            alarms += len(g.alarms)
        assert lane_core.changed.keys() == robot_core.changed.keys(), t
        lane_core.changed.clear()
        robot_core.changed.clear()
        if t % 25 == 24:
            _replay(streams, robots, lane_core, robot_core)
            _same_columns(lane_core, robot_core, robots)
    _replay(streams, robots, lane_core, robot_core, last=EVENTS)
    assert lane_core.state() == robot_core.state()
    _same_columns(lane_core, robot_core, robots)
    seqs = list(range(len(robots)))
    for a, b in zip(
        lane_core.estimate_batches("s", robots, seqs, set(robots[::2]), 5.0),
        robot_core.estimate_batches("s", robots, seqs, set(robots[::2]), 5.0),
        strict=True,
    ):
        for field in dataclasses.fields(a):
            x, y = getattr(a, field.name), getattr(b, field.name)
            assert np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y, field.name
    total = sum(int(lane_core.robots[r].total.sum()) for r in robots)
    assert total == ROBOTS * EVENTS
    assert sum(laned) > 0.6 * total, "the lane took too few events for this test to say anything"
    assert alarms >= 4, "no drift alarm fired: the detectors' chunk path went untested"
