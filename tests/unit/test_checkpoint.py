"""Checkpoints: a flipped, truncated or hand-edited checkpoint is never used, not even in part."""

import multiprocessing
from pathlib import Path

import msgpack
import numpy as np
import pytest

from estimator import checkpoint
from estimator.service import EstimatorCore
from protocol.durable import seal
from protocol.event_columns import EventColumns
from protocol.keys import Robot
from protocol.plant_io import plant_fingerprint
from robot_sim import MarkovRobot
from tests.support.events import events_from, ingest

Q0_S = 15  # (q0, s): the Pioneer's q0 has this one event, its index


def _in_segment_2(state, start):
    """r1's q0 put in segment 2, starting at `start`."""
    drift = state["robots"]["r1"]["drift"]
    drift["segments"][0] = 2
    drift["starts"].append([0, start])


@pytest.fixture
def saved(pioneer, rng, tmp_path):
    core = EstimatorCore(pioneer)
    ingest(core, events_from(pioneer, "r1", rng, 400) + events_from(pioneer, "r2", rng, 300))
    core.note_policy("r1", 1, [("q2", "i")])
    core.declare_gap("r2", 301, 320, "unlogged")
    path = tmp_path / "estimator.ckpt"
    checkpoint.save(path, plant_fingerprint(pioneer), core.state())
    return path, core.state()


def test_a_sound_checkpoint_loads_exactly(pioneer, saved):
    path, state = saved
    assert checkpoint.load(path, pioneer, plant_fingerprint(pioneer)) == state


def test_every_bit_flip_and_every_truncation_is_refused(pioneer, saved):
    path, _ = saved
    pristine, fingerprint = path.read_bytes(), plant_fingerprint(pioneer)
    flip = lambda at: pristine[:at] + bytes([pristine[at] ^ (1 << (at % 8))]) + pristine[at + 1 :]  # noqa: E731
    damaged = [flip(at) for at in range(len(pristine))]
    damaged += [pristine[:size] for size in range(0, len(pristine), 7)]
    for data in damaged:
        path.write_bytes(data)
        with pytest.raises(checkpoint.CheckpointError):
            checkpoint.load(path, pioneer, fingerprint)


@pytest.mark.parametrize(
    "edit",
    [
        lambda s: s["robots"]["r1"].update(last_seq=s["robots"]["r1"]["last_seq"] - 500),
        lambda s: s["robots"]["r1"].update(last_seq=s["robots"]["r1"]["last_seq"] + 1),
        lambda s: s["robots"]["r1"]["by_version"]["0"].__setitem__(0, 7),  # q0 --a--> is no transition
        lambda s: s["robots"]["r1"]["by_version"]["0"].pop(),
        lambda s: s["robots"]["r2"]["gaps"][0].__setitem__(3, 5),  # the gap's counted seqs
        lambda s: s["robots"]["r2"]["monitor"].update(n_events=1),
        lambda s: s["robots"]["r1"].update(head_seq=0),
        lambda s: s["policies"]["r1"]["1"].append([0, 1]),  # (q0, A): A cannot be disabled
        lambda s: s.update(extra=1),
        lambda s: s["robots"]["r1"].pop("drift"),
        lambda s: s["robots"]["r1"]["drift"]["segments"].__setitem__(4, 0),  # segments number from 1
        lambda s: s["robots"]["r1"]["drift"]["segments"].pop(),
        lambda s: s["robots"]["r1"]["drift"]["starts"].append([0, [0] * 22]),  # segment 1 starts at 0
        lambda s: s["robots"]["r1"]["drift"]["segments"].__setitem__(0, 2),  # segment 2 with no start
        lambda s: _in_segment_2(s, [0] * Q0_S + [10**6] + [0] * 6),  # begun after more visits than there were
        lambda s: _in_segment_2(s, [0] * 21),  # a start of the wrong length
        lambda s: s["robots"]["r1"]["drift"]["pending"].append(3),  # a start pending in segment 1: no alarm began it
    ],
)
def test_a_resealed_hand_edit_fails_the_invariants(pioneer, saved, edit):
    """Even a tool that rewrites the checksum cannot make an inconsistent state pass."""
    path, state = saved
    edit(state)
    payload = checkpoint.payload_of(plant_fingerprint(pioneer), state)  # the repeat agrees: the invariants refuse it
    path.write_bytes(seal(b"lmidckpt", checkpoint.CHECKPOINT_VERSION, payload))
    with pytest.raises(checkpoint.CheckpointError, match="inconsistent"):
        checkpoint.load(path, pioneer, plant_fingerprint(pioneer))


def _save_many(path: str, fingerprint: str, state: dict, times: int, start) -> None:
    start.wait(60)  # both writers begin together, so their saves overlap
    for _ in range(times):
        checkpoint.save(Path(path), fingerprint, state)


def test_two_writers_of_one_checkpoint_never_share_a_temporary_file(pioneer, saved, tmp_path):
    """Two processes saving the same checkpoint at once (the old shared `.ckpt.tmp` killed both):
    every save succeeds, the file is always whole, and no temporary is left behind."""
    path, state = saved
    context = multiprocessing.get_context("spawn")
    start = context.Barrier(2)
    arguments = (str(path), plant_fingerprint(pioneer), state, 30, start)
    writers = [context.Process(target=_save_many, args=arguments) for _ in range(2)]
    for writer in writers:
        writer.start()
    for writer in writers:
        writer.join(120)
    assert [w.exitcode for w in writers] == [0, 0]
    assert checkpoint.load(path, pioneer, plant_fingerprint(pioneer)) == state
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_checkpoints_are_spaced_so_that_taking_them_costs_at_most_their_share():
    assert checkpoint.next_checkpoint_in(1.0, 0.001) == 1.0  # cheap: the interval asked for
    for cost_s in (0.02, 0.08, 0.5, 5.0):  # a thousand robots and more
        spaced = checkpoint.next_checkpoint_in(1.0, cost_s)
        assert spaced >= 1.0 and cost_s / spaced <= checkpoint.CHECKPOINT_SHARE + 1e-12


@pytest.mark.parametrize("old", [2, 3])
def test_a_checkpoint_of_an_earlier_format_is_refused_by_its_format(pioneer, saved, old):
    """Format 2 kept the counts without the drift segments: restoring it would put the old plant's
    visits back into the evidence at segment 1's budget, so it is refused and recounted from the log.
    Format 3 had no repeat of the untied fields, so a change in one of them could not be told."""
    path, state = saved
    if old == 2:
        del state["robots"]["r1"]["drift"], state["robots"]["r2"]["drift"]
    payload = msgpack.packb({"plant": plant_fingerprint(pioneer), "state": state}, use_bin_type=True)
    path.write_bytes(seal(b"lmidckpt", old, payload))
    with pytest.raises(checkpoint.CheckpointError, match=f"has format {old}, this lmid reads 4"):
        checkpoint.load(path, pioneer, plant_fingerprint(pioneer))


def _evidence(core):
    message = core.messages(Robot("r1"), 1, 0.0, status=False)["pi_tilde"]
    return message["evidence"], message["segments"]


def test_a_restart_keeps_the_drift_segments_so_the_evidence_goes_on_as_if_it_never_stopped(pioneer, tmp_path):
    """Issue 24's restart: q16's self-loop steps from 0.60 to 0.70, the detector fires on q16, and the
    estimator is checkpointed and restarted, once straight after the alarm (its segment's start still
    pending) and once later. Before, the restored q16 was back in segment 1 with every visit of the old
    plant. Now it keeps its segment number and evidence, and fed the same events goes on exactly as the
    estimator that never stopped."""
    q16 = pioneer.state_index["q16"]
    rising = pioneer.nominal_pi_tilde().copy()
    rising[q16, pioneer.event_index["X"]], rising[q16, pioneer.event_index["s"]] = 0.70, 0.25
    robot = MarkovRobot(pioneer, pioneer.nominal_pi_tilde(), np.random.default_rng(11))
    chunks = [robot.run(1000) for _ in range(20)]
    robot.set_pi_tilde(rising)
    chunks += [robot.run(1000) for _ in range(30)]
    path, fingerprint = tmp_path / "estimator.ckpt", plant_fingerprint(pioneer)

    def restarted(core):
        checkpoint.save(path, fingerprint, core.state())
        again = EstimatorCore(pioneer)
        again.restore(checkpoint.load(path, pioneer, fingerprint))
        return again

    core, restored, seq, alarmed = EstimatorCore(pioneer), None, 1, False
    for k, (states, events) in enumerate(chunks):
        columns = EventColumns(np.arange(seq, seq + states.size), states, events, np.zeros(states.size, np.int64))
        seq += states.size
        alarms = core.ingest("r1", columns).alarms
        if restored is not None:
            restored.ingest("r1", columns)
            assert _evidence(restored) == _evidence(core)
        if not alarmed and any(a.state == q16 for a in alarms):
            alarmed, restored = True, restarted(core)  # no evidence taken since the alarm: its start is pending
            evidence, segments = _evidence(core)
            assert _evidence(restored) == (evidence, segments) and segments[q16] >= 2
            assert sum(evidence[q16]) < core.robots["r1"].counts[q16].sum() / 2  # the old plant's visits left out
        if k == 40:
            assert restored is not None, "the detector never fired on q16"
            restored = restarted(restored)  # a second lifetime goes on numbering from the first's
            assert _evidence(restored) == _evidence(core)
    assert restored is not None and _evidence(restored)[1][q16] >= 2
