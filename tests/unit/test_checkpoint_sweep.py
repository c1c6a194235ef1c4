"""A checkpoint whose payload was changed and sealed again: every bit of it, one at a time.

The seal (a SHA-256 over the payload) refuses any bit flipped after the writer sealed; a tool (or a
bug) that changes the payload and seals it again passes it. Then the payload must prove itself
(`estimator.checkpoint`): each such checkpoint is either refused, in one line, like any other bad
one, or restores to exactly the state that was written (a flip with no meaning; the test counts them, and
finds none in this encoding). Never an error of another kind, never a changed state. The sweep
flips every bit of a realistic payload (three robots, two policy versions, a declared gap, a head
ahead, rules met, drift segments 2 and 3 with a start pending): 22 016 flips, in a few seconds.
"""

import time

import numpy as np
import pytest

from estimator import checkpoint
from estimator.service import EstimatorCore
from estimator.stopping import StoppingConfig
from protocol.durable import seal
from protocol.plant_io import plant_fingerprint
from tests.support.events import events_from, ingest

CONFIG = StoppingConfig(epsilon=0.2, eta=0.3)  # bounds that a few hundred events reach: rules met, not all zeros
SHARDS = 4  # the sweep's bits in this many tests, so that pytest -n spreads them
COLUMNS = (
    "total",
    "current",
    "version",
    "used",
    "seq",
    "visits",
    "gaussian_met_at",
    "row_met_at",
    "imbalance",
    "monitor",
)


def realistic(plant) -> dict:
    """Three robots' state: two policy versions (counts under both), a declared gap, a head ahead of the
    count, rules met and not, rows in drift segments 2 and 3 (one start still pending)."""
    rng = np.random.default_rng(7)
    core = EstimatorCore(plant, CONFIG)
    ingest(core, events_from(plant, "r1", rng, 150) + events_from(plant, "r2", rng, 120))
    core.note_policy("r1", 1, [("q2", "i")])
    core.note_policy("r1", 2, [("q2", "i"), ("q3", "i")])
    ingest(core, events_from(plant, "r1", rng, 60, policy=2, start_seq=151))
    core.declare_gap("r2", 121, 130, "unlogged")
    ingest(core, events_from(plant, "r2", rng, 40, start_seq=131) + events_from(plant, "r3", rng, 90))
    core.note_head("r3", 97)
    drift, counts = core.robots["r1"].drift, core.robots["r1"].counts
    visited = [row for row in range(plant.n_states) if counts[row].sum() > 4][:2]
    segments = [1] * plant.n_states
    segments[visited[0]], segments[visited[1]] = 2, 3
    starts = [[row, (counts[row] // 2).tolist()] for row in sorted(visited)]
    drift.restore({"segments": segments, "starts": starts, "pending": [visited[1]]})
    return core.state()


@pytest.fixture(scope="module")
def pristine(pioneer):
    state = realistic(pioneer)
    fingerprint = plant_fingerprint(pioneer)
    assert checkpoint.check_state(pioneer, state, CONFIG) is None
    assert state["robots"]["r1"]["drift"]["pending"] and len(state["robots"]["r1"]["by_version"]) == 2
    assert state["robots"]["r2"]["gaps"] and state["robots"]["r3"]["head_seq"] > state["robots"]["r3"]["last_seq"]
    monitors = [track["monitor"] for track in state["robots"].values()]
    assert any(m["pf_met_at"] for m in monitors) and not all(m["pf_met_at"] for m in monitors)
    assert any(map(any, (m["gaussian_met_at"] for m in monitors)))
    reference = EstimatorCore(pioneer, CONFIG)
    reference.restore(state)
    return fingerprint, checkpoint.payload_of(fingerprint, state), state, reference


def _slots(core):
    """Every column a restore writes, for each restored robot's slot."""
    return {name: getattr(core.columns, name)[: len(core.robots)].tolist() for name in COLUMNS}


@pytest.mark.parametrize("shard", range(SHARDS))
def test_every_payload_bit_flipped_and_resealed_is_refused_or_restores_the_same(pioneer, pristine, shard):
    fingerprint, payload, state, reference = pristine
    wanted = checkpoint._packed(state)
    outcomes = {"refused": 0, "restored": 0}
    reasons: dict[str, int] = {}
    began = time.process_time()
    flipped = bytearray(payload)
    for at in range(shard, len(payload), SHARDS):
        for bit in range(8):
            flipped[at] ^= 1 << bit
            sealed = seal(b"lmidckpt", checkpoint.CHECKPOINT_VERSION, bytes(flipped))
            flipped[at] ^= 1 << bit
            try:
                loaded = checkpoint.read(sealed, "checkpoint", pioneer, fingerprint, CONFIG)
            except checkpoint.CheckpointError as exc:
                reason = str(exc)
                assert reason and "\n" not in reason, f"byte {at} bit {bit}: {reason!r}"
                key = reason.split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
                outcomes["refused"] += 1
                continue
            assert checkpoint._packed(loaded) == wanted, f"byte {at} bit {bit}: accepted changed"
            again = EstimatorCore(pioneer, CONFIG)
            again.restore(loaded)
            assert checkpoint._packed(again.state()) == wanted
            assert _slots(again) == _slots(reference), f"byte {at} bit {bit}: restored differently"
            outcomes["restored"] += 1
    flips = 8 * len(range(shard, len(payload), SHARDS))
    assert sum(outcomes.values()) == flips
    print(f"shard {shard}: {flips} flips, {outcomes}, {time.process_time() - began:.1f} s CPU, reasons {reasons}")


def test_a_robot_renamed_in_the_payload_and_resealed_is_refused(pioneer, pristine):
    """r3 renamed s3 (one bit: 'r' is 0x72, 's' 0x73), the seal made again: before, r3 was recounted
    from its log and a phantom s3 kept for ever. Refused whether the estimator serves every robot
    (the repeat of the names disagrees) or a list of them."""
    fingerprint, payload, _, _ = pristine
    at = payload.index(b"\xa2r3")  # the state's r3 (a fixstr of 2), before the repeat's
    renamed = payload[: at + 1] + b"s3" + payload[at + 3 :]
    sealed = seal(b"lmidckpt", checkpoint.CHECKPOINT_VERSION, renamed)
    for robots, why in ((None, "its repeat of the untied fields differs"), (("r1", "r2", "r3"), "s3 is not one")):
        with pytest.raises(checkpoint.CheckpointError, match=f"inconsistent: .*{why}"):
            checkpoint.read(sealed, "checkpoint", pioneer, fingerprint, CONFIG, robots)


def test_a_robot_the_estimator_does_not_serve_refuses_the_checkpoint(pioneer, pristine):
    """Even written as the writer writes it, repeat and all: with a list of robots, one not on it is refused."""
    fingerprint, _, state, _ = pristine
    renamed = {**state, "robots": {("s3" if r == "r3" else r): t for r, t in state["robots"].items()}}
    sealed = seal(b"lmidckpt", checkpoint.CHECKPOINT_VERSION, checkpoint.payload_of(fingerprint, renamed))
    with pytest.raises(checkpoint.CheckpointError, match="robot s3 is not one this estimator serves"):
        checkpoint.read(sealed, "checkpoint", pioneer, fingerprint, CONFIG, ("r1", "r2", "r3"))
    assert checkpoint.read(sealed, "checkpoint", pioneer, fingerprint, CONFIG, ("r1", "r2", "s3")) == renamed


@pytest.mark.parametrize("robots", [None, ("r1", "r2", "r3")])
def test_the_estimator_refuses_a_renamed_robot_as_any_bad_checkpoint(pioneer, pristine, tmp_path, robots):
    """The agent's path: one line saying why, the file moved aside, nothing restored (so r3 is recounted
    from its log, and no phantom s3 is kept); a sound checkpoint beside it is used."""
    from agents.processes.estimator import EstimatorConfig, checkpoint_path, open_state

    fingerprint, payload, state, _ = pristine
    config = EstimatorConfig(robots, tmp_path / "state", stopping=CONFIG)
    path = checkpoint_path(config.state_dir, pioneer)
    path.parent.mkdir(parents=True)
    at = payload.index(b"\xa2r3")
    path.write_bytes(seal(b"lmidckpt", checkpoint.CHECKPOINT_VERSION, payload[: at + 1] + b"s3" + payload[at + 3 :]))
    said: list[str] = []
    lock, saved, why = open_state(config, pioneer, said.append)
    lock.close()
    assert saved is None and why and len(said) == 1 and "recounting from the event logs" in said[0]
    assert not path.exists() and len(list(config.state_dir.glob("*.bad-*"))) == 1
    checkpoint.save(path, fingerprint, state)
    lock, saved, why = open_state(config, pioneer, said.append)
    lock.close()
    assert saved == state and not why and len(said) == 1
