"""A shard's batch on the wire: one message per tick carrying every robot with news, as columns.

An estimator shard counts many robots. Publishing one μ message per robot and per tick costs a
put, a router hop and a delivery for each (some 50–100 µs of CPU per message on a 2-core machine),
so a shard publishes one `estimate_batch` per tick instead, on `lmid/shard/<shard>/estimate/batch`
(`protocol.keys.shard_batch`): the key names the shard, so an access table lets exactly that shard
say it, and a reader can refuse an entry for a robot the shard does not own.

The batch is the typed value `protocol.inbound.EstimateBatch`, numpy columns across its robots.
`encode` turns it into the schema's map (`protocol.messages`, kind "estimate_batch") and checks it
there, as every encode is; `protocol.inbound.estimate_batch` reads it back into the same value. The
numeric columns travel packed, little-endian int64 or float64 in row-major order (a msgpack bin
each): a shard sends some hundred robots a tick, and as msgpack lists their numbers cost more to
pack, check and unpack than everything else the shard does for them. Readers also take the
columns as lists (the form of earlier shards), so a mixed fleet works. The
rule-input matrices (π̃, counts, evidence: n×m each) travel only on `cells`, the plant's transitions
(35 of 374 elements for the Pioneer plant), so a robot's rule input is some 400 bytes.

`mu_fields` gives a robot's own `estimate/mu` message from its entry: the per-robot keys stay for
people and the client, with the same values as the batch.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol import messages
from protocol.inbound import EstimateBatch


def encode(batch: EstimateBatch) -> bytes:
    """The batch as msgpack, checked against its schema. `ValueError` if a rule-input matrix is
    nonzero off `cells` (the builder's mistake: those elements would be lost on the wire)."""
    rows, cols = batch.cells[:, 0], batch.cells[:, 1]
    off = np.ones(batch.pi_tilde.shape[1:], dtype=bool)
    off[rows, cols] = False
    if any(matrix[:, off].any() for matrix in (batch.pi_tilde, batch.counts, batch.evidence)):
        raise ValueError("an estimate batch holds a nonzero element off its cells")
    fields: dict[str, Any] = {
        "shard": batch.shard,
        "plant": batch.plant,
        "t": batch.t,
        "states": list(batch.states),
        "events": list(batch.events),
        "theta": batch.theta.tolist(),
        "mode": batch.mode,
        "cells": batch.cells.tolist(),
        "robots": list(batch.robots),
        "seq": _ints(batch.seq),
        "n_events": _ints(batch.n_events),
        "policy": _ints(batch.policy),
        "mu": _floats(batch.mu),
        "mu_supervised": _floats(batch.mu_supervised),
        "decide": _ints(batch.decide),
        "pi_tilde": _floats(batch.pi_tilde[:, rows, cols]),
        "counts": _ints(batch.counts[:, rows, cols]),
        "evidence": _ints(batch.evidence[:, rows, cols]),
        "segments": _ints(batch.segments),
        "concentration": _floats(batch.concentration),
    }
    for name in ("mu", "mu_supervised", "pi_tilde", "concentration"):
        if not np.isfinite(np.frombuffer(fields[name], dtype="<f8")).all():
            raise ValueError(f"an estimate batch's {name} holds NaN or infinity")
    return messages.encode("estimate_batch", fields)


def _ints(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<i8").tobytes()


def _floats(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<f8").tobytes()


def mu_fields(batch: EstimateBatch, k: int) -> dict[str, Any]:
    """The `estimate/mu` message of the batch's k-th robot (for `messages.encode("mu", ...)`)."""
    return {
        "robot": batch.robots[k],
        "plant": batch.plant,
        "seq": int(batch.seq[k]),
        "t": batch.t,
        "states": list(batch.states),
        "mu": batch.mu[k].tolist(),
        "mu_supervised": batch.mu_supervised[k].tolist(),
        "policy": int(batch.policy[k]),
        "n_events": int(batch.n_events[k]),
    }
