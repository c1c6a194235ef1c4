"""Attack on claim 2: `inbound.read` of a shard batch never yields NaN/inf, negative counts, a wrong
shape, or an exception other than Rejected; list columns read the same as packed ones."""

import msgpack
import numpy as np
import pytest

from estimator.service import EstimatorCore
from protocol import batches, inbound, keys
from protocol.errors import Rejected
from tests.support.events import events_from, ingest

KEY = keys.shard_batch("a")


def _payload(pioneer):
    rng = np.random.default_rng(5)
    core = EstimatorCore(pioneer)
    robots = ["r0", "r1", "r2", "r3"]
    for k, r in enumerate(robots):
        ingest(core, events_from(pioneer, r, rng, 50 + 20 * k))
    (batch,) = core.estimate_batches("a", robots, [5, 6, 7, 8], set(robots), 1.0)
    return batches.encode(batch)


def _wire(payload, **change):
    message = msgpack.unpackb(payload)
    message.update(change)
    return msgpack.packb(message)


def _finite_everywhere(b):
    for name in ("theta", "mu", "mu_supervised", "pi_tilde", "concentration"):
        assert np.isfinite(getattr(b, name)).all(), name
    assert np.isfinite(b.t), "t"


@pytest.mark.parametrize("column", ["mu", "mu_supervised", "concentration", "pi_tilde"])
@pytest.mark.parametrize("filler", ["nan", "inf", None])
def test_list_column_of_strings_or_none_gives_nan(pioneer, column, filler):
    """A list column whose elements are the strings 'nan'/'inf' or None (msgpack nil): the schema's
    finiteness check skips str/None, and np.array(..., dtype=float) turns them into NaN/inf."""
    payload = _payload(pioneer)
    shape = {"mu": (4, 17), "mu_supervised": (4, 17), "concentration": (4, 17), "pi_tilde": (4, 35)}[column]
    bad = _wire(payload, **{column: [[filler] * shape[1]] * shape[0]})
    try:
        read = inbound.read(KEY, bad)
    except Rejected:
        return
    _finite_everywhere(read)


@pytest.mark.parametrize("filler", ["nan", "-inf", None])
def test_theta_of_strings(pioneer, filler):
    payload = _payload(pioneer)
    try:
        read = inbound.read(KEY, _wire(payload, theta=[filler] * 17))
    except Rejected:
        return
    _finite_everywhere(read)


def test_string_numbers_accepted_as_counts(pioneer):
    """seq as a list of strings: read as numbers (type confusion; not in the schema's contract)."""
    payload = _payload(pioneer)
    try:
        read = inbound.read(KEY, _wire(payload, seq=["5", "6", "7", "8"]))
    except Rejected:
        return
    pytest.fail(f"seq of strings accepted: {read.seq}")


@pytest.mark.parametrize("value", [2**53 + 1, 2**62 + 1, 2**62 + 512])
def test_list_ints_read_as_packed(pioneer, value):
    """Big counts: the packed int64 path and the list (float) path disagree."""
    payload = _payload(pioneer)
    packed_col = np.array([value, 6, 7, 8], dtype="<i8").tobytes()
    outcomes = []
    for form in (packed_col, [value, 6, 7, 8]):
        try:
            outcomes.append(int(inbound.read(KEY, _wire(payload, n_events=form)).n_events[0]))
        except Rejected as exc:
            outcomes.append(f"Rejected({exc.reason})")
    assert outcomes[0] == outcomes[1], outcomes


def test_random_mutations_only_reject(pioneer):
    """Random byte flips / truncations / field swaps: Rejected or a sane batch, nothing else."""
    payload = _payload(pioneer)
    message = msgpack.unpackb(payload)
    rng = np.random.default_rng(0)
    names = list(message)
    odd = [
        None,
        True,
        -1,
        2**64 - 1,
        -(2**63),
        1.5,
        float("nan"),
        "x",
        b"",
        b"\x00" * 8,
        [],
        [[]],
        {},
        [None],
        [[1, 2], [3]],
        ["nan"],
        [True] * 4,
        msgpack.ExtType(1, b"ab"),
        [msgpack.ExtType(1, b"ab")],
        [{}],
    ]
    bad = []
    for trial in range(4000):
        m = dict(message)
        kind = trial % 3
        if kind == 0:
            m[names[rng.integers(len(names))]] = odd[rng.integers(len(odd))]
            blob = msgpack.packb(m)
        elif kind == 1:
            blob = bytearray(payload)
            for _ in range(int(rng.integers(1, 4))):
                blob[int(rng.integers(len(blob)))] = int(rng.integers(256))
            blob = bytes(blob)
        else:
            blob = payload[: int(rng.integers(len(payload)))]
        try:
            read = inbound.read(KEY, blob)
        except Rejected:
            continue
        except Exception as exc:
            bad.append(("exception", type(exc).__name__, str(exc)[:80]))
            continue
        try:
            _finite_everywhere(read)
            r, n = len(read.robots), len(read.states)
            assert read.mu.shape == (r, n) and read.seq.shape == (r,)
            for name in ("seq", "n_events", "policy", "counts", "evidence", "segments"):
                assert (getattr(read, name) >= 0).all(), name
        except AssertionError as exc:
            bad.append(("bad value", str(exc)[:80]))
    assert not bad, bad[:10]
