"""Attack on claim 1: `EstimatorCore.ingest_tick` == `ingest` robot by robot.

Adversarial cases beyond tests/unit/test_lane.py: robots added mid-run past 64 and 128 (growth in the
middle), checkpoints restored into fresh cores then more ticks, mismatch set after events, policy
versions that jump back, empty EventColumns items, declared gaps, trusted replays, and the same
robot twice in one tick."""

import numpy as np
import pytest

import tests.unit.test_lane as base
from estimator.service import EstimatorCore
from protocol.event_columns import EventColumns
from robot_sim import MarkovRobot


def _results(results):
    return {
        r: (
            x.accepted,
            x.alarms,
            x.behind,
            x.repeats,
            [str(e) for e in x.refused],
            [(g.first, g.last, g.reason, g.counted) for g in x.gaps],
        )
        for r, x in results.items()
    }


def _per_robot(core, items):
    want = {}
    for robot, events in items:
        result = core.ingest(robot, events)
        if result.refused or result.repeats or result.gaps or result.alarms or result.behind:
            want[robot] = result
    return want


def _stream(plant, rng, n, drift):
    nominal = plant.nominal_pi_tilde()
    sim = MarkovRobot(plant, nominal, rng)
    if drift:
        half = n // 2
        a = sim.run(half)
        moved = np.where(plant.defined, np.roll(nominal, 1, axis=1) + 0.05, 0.0)
        moved = moved / moved.sum(axis=1, keepdims=True) * (1.0 - plant.theta)[:, None]
        sim.set_pi_tilde(moved)
        b = sim.run(n - half)
        states, events = np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1]])
    else:
        states, events = sim.run(n)
    # policy versions per seq: 0, then 1, then 3, with stretches of 2 after 3 (a version that jumps back)
    policy = np.zeros(n, dtype=np.int64)
    cuts = sorted(rng.choice(np.arange(10, n - 10), size=3, replace=False).tolist())
    policy[cuts[0] :] = 1
    policy[cuts[1] :] = 3
    policy[cuts[2] : cuts[2] + 40] = 2
    return EventColumns(np.arange(1, n + 1, dtype=np.int64), states.astype(np.int64), events.astype(np.int64), policy)


POLICIES = {0: [], 1: [("q2", "i")], 2: [("q3", "l"), ("q14", "i")], 3: [("q1", "o"), ("q2", "a")]}


def _compare(a, b, robots):
    assert a.state() == b.state()
    base._same_columns(a, b, [r for r in robots if r in a.robots])
    for r in robots:
        if r in a.robots:
            x, y = a.robots[r], b.robots[r]
            assert x.version == y.version, r
            assert {k: v.tolist() for k, v in x.by_version.items()} == {
                k: v.tolist() for k, v in y.by_version.items()
            }, r


def _restore(core, plant, mismatched):
    fresh = EstimatorCore(plant)
    fresh.restore(core.state())
    for r in mismatched:
        fresh.track(r).mismatch = "other plant"
    return fresh


@pytest.mark.parametrize("seed,restores", [(11, (150, 420)), (12, (150, 420)), (13, tuple(range(30, 2000, 45)))])
def test_lane_equals_per_robot_adversarial(pioneer, seed, restores, monkeypatch):
    import estimator.service as service

    laned = []
    real = service.count
    monkeypatch.setattr(service, "count", lambda *a: (laned.append(int(a[3].sizes.sum())), real(*a))[1])
    rng = np.random.default_rng(seed)
    n_robots, n_events = 150, 900
    robots = [f"r{k}" for k in range(n_robots)]
    lengths = {r: (20000 if k % 10 == 0 else n_events) for k, r in enumerate(robots)}
    streams = {r: _stream(pioneer, rng, lengths[r], drift=(k % 10 == 0)) for k, r in enumerate(robots)}
    pos = {r: 1 for r in robots}
    lane, ref = EstimatorCore(pioneer), EstimatorCore(pioneer)
    mismatched: set[str] = set()
    lost: dict[str, list[int]] = {r: [] for r in robots}
    alarms = 0
    t = 0
    while any(pos[r] <= lengths[r] for r in robots):
        t += 1
        active = robots[: min(n_robots, 10 + t)]  # robots join tick by tick: growth past 64, 128 mid-run
        items = []
        order = list(active)
        rng.shuffle(order)
        for robot in order:
            if pos[robot] > lengths[robot]:
                continue
            columns = streams[robot]
            size = int(rng.integers(0, 6))
            size = size * 8 if lengths[robot] > n_events else size
            seqs = list(range(pos[robot], min(lengths[robot], pos[robot] + size - 1) + 1))
            pos[robot] += size
            roll = rng.random()
            if roll < 0.05 and seqs:
                lost[robot] += seqs  # missing on the way
                continue
            if roll < 0.08 and seqs:
                seqs = seqs + seqs[:1]  # a duplicate
            if roll < 0.10 and len(seqs) > 1:
                seqs = seqs[::-1]  # late / out of order
            picked = base._pick(columns, seqs) if seqs else EventColumns.of_rows([])
            # a policy is known when its first event comes, (sometimes) not before
            for v in set(picked.policy.tolist()):
                if v and v not in lane.policies.get(robot, {}) and rng.random() < 0.9:
                    for core in (lane, ref):
                        core.note_policy(robot, v, POLICIES[v])
            if picked.size or t % 13 == 0:
                items.append((robot, picked))  # now and then empty: EventColumns of size 0
        got = lane.ingest_tick(items)
        want = _per_robot(ref, items)
        assert _results(got) == _results(want), t
        for res in got.values():
            alarms += len(res.alarms)
        assert set(lane.changed) == set(ref.changed), t
        lane.changed.clear()
        ref.changed.clear()
        # now and then: replays (trusted), declared gaps, mismatches, checkpoints
        if t % 7 == 0:
            for robot in active:
                if lost[robot] and rng.random() < 0.5:
                    first = min(lost[robot])
                    lane.track(robot)
                    track = ref.track(robot)
                    if rng.random() < 0.3 and first > track.last_seq:
                        last = first + int(rng.integers(0, 3))
                        for core in (lane, ref):
                            core.declare_gap(robot, first, last, "lost")
                        lost[robot] = [s for s in lost[robot] if s > last]
                    else:
                        top = max(lost[robot])
                        page = base._pick(streams[robot], list(range(max(1, track.last_seq - 2), top + 1)))
                        a, b = lane.ingest(robot, page, trusted=True), ref.ingest(robot, page, trusted=True)
                        assert _results({"x": a}) == _results({"x": b})
                        lost[robot] = []
        if t == 40:
            for robot in ("r3", "r20"):
                mismatched.add(robot)
                lane.robots[robot].mismatch = ref.robots[robot].mismatch = "other plant"
        if t in restores:
            _compare(lane, ref, active)
            lane, ref = _restore(lane, pioneer, mismatched), _restore(ref, pioneer, mismatched)
            lost = {r: [] for r in robots}  # held events are not in a checkpoint: replay up to the head below
            for robot in active:
                if robot in mismatched:
                    continue
                page = base._pick(
                    streams[robot],
                    list(
                        range(
                            lane.track(robot).last_seq + 1 + 0 * ref.track(robot).last_seq,
                            min(pos[robot], lengths[robot] + 1),
                        )
                    ),
                )
                if page.size:
                    for core in (lane, ref):
                        core.ingest(robot, page, trusted=True)
        if t % 20 == 0:
            _compare(lane, ref, active)
    _compare(lane, ref, robots)
    assert len(lane.robots) == n_robots and lane.columns.capacity >= 256
    assert alarms > 0 or len(restores) > 2
    total = sum(int(lane.robots[r].total.sum()) for r in lane.robots)
    print("laned", sum(laned), "of", total, "alarms", alarms)
    assert sum(laned) > 0.15 * total  # batches of more than SMALL_BATCH events go robot by robot


def test_same_robot_twice_in_one_tick_same_seqs(pioneer):
    """The same robot twice in one tick, with the same two events (a duplicated delivery)."""
    rng = np.random.default_rng(0)
    s, e = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(2)
    ev = EventColumns(np.array([1, 2]), s.astype(np.int64), e.astype(np.int64), np.zeros(2, dtype=np.int64))
    lane, ref = EstimatorCore(pioneer), EstimatorCore(pioneer)
    got = lane.ingest_tick([("r1", ev), ("r1", ev)])
    want = _per_robot(ref, [("r1", ev), ("r1", ev)])
    print("lane:", int(lane.robots["r1"].total.sum()), "counted, last_seq", lane.robots["r1"].last_seq, got)
    print("ref :", int(ref.robots["r1"].total.sum()), "counted, last_seq", ref.robots["r1"].last_seq, want)
    assert int(lane.robots["r1"].total.sum()) == int(ref.robots["r1"].total.sum()) == 2


def test_same_robot_twice_in_one_tick_consecutive(pioneer):
    """The same robot twice in one tick: seqs 1,2 then 3,4."""
    rng = np.random.default_rng(0)
    s, e = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), rng).run(4)
    cols = EventColumns(np.arange(1, 5), s.astype(np.int64), e.astype(np.int64), np.zeros(4, dtype=np.int64))
    a, b = base._pick(cols, [1, 2]), base._pick(cols, [3, 4])
    lane, ref = EstimatorCore(pioneer), EstimatorCore(pioneer)
    got = lane.ingest_tick([("r1", a), ("r1", b)])
    want = _per_robot(ref, [("r1", a), ("r1", b)])
    print("lane:", lane.robots["r1"].last_seq, dict(lane.robots["r1"].sequence.held), _results(got))
    print("ref :", ref.robots["r1"].last_seq, dict(ref.robots["r1"].sequence.held), _results(want))
    assert lane.state() == ref.state()
    assert _results(got) == _results(want)
