"""Event payloads as columns: the estimator's hot path, parsed in C (`_event_columns.c`).

A burst of one robot's event payloads becomes `EventColumns`, four int64 arrays (seq, state
index, event index, policy version), in one compiled pass that makes no Python object per event.
That is what the estimator counts, with numpy.

`ColumnDecoder.decode` accepts only the plain case: every payload a valid event message of this
robot and plant (a map, or an array of maps) with exactly the schema's fields, and every
transition one the plant has. It returns None for anything else, malformed or merely unusual (an
extra field, a repeated key, "v" sent as 1.0), and the caller takes the reference path,
`messages.decode_many`, which accepts or rejects each payload and names the reason. The parser
never accepts what the reference rejects (tests/unit/test_event_columns.py checks both on
thousands of mutated payloads); it may refuse what the reference accepts, which costs only speed.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

import protocol._event_columns as _event_columns
from protocol.messages import MAX_EVENTS_PER_MESSAGE, MAX_PAYLOAD_BYTES
from protocol.plant import Plant


class EventColumns(NamedTuple):
    """Events in arrival order, one int64 array per field the estimator counts."""

    seq: np.ndarray
    state: np.ndarray
    event: np.ndarray
    policy: np.ndarray

    @classmethod
    def of_rows(cls, rows: list[tuple[int, int, int, int]]) -> EventColumns:
        """Columns of (seq, state, event, policy) rows; none gives empty columns."""
        table = np.array(rows, dtype=np.int64).reshape(len(rows), 4)
        return cls(*(np.ascontiguousarray(column) for column in table.T))

    @classmethod
    def joined(cls, parts: list[EventColumns]) -> EventColumns:
        """The events of `parts`, one after the other."""
        return cls(*(np.concatenate(column) for column in zip(*parts, strict=True)))

    @property
    def size(self) -> int:
        """The number of events."""
        return len(self.seq)


class ColumnDecoder:
    """The parser's lookup table for one plant: its state and event names, and δ."""

    def __init__(self, plant: Plant) -> None:
        delta = np.ascontiguousarray(plant.delta, dtype=np.int64)
        self._table = _event_columns.table(list(plant.state_names), list(plant.event_names), delta.tobytes())

    def decode(self, payloads: list[bytes], robot: str) -> EventColumns | None:
        """The events of `payloads`, in order, if every one is a plain valid event of `robot`; else None."""
        parsed = _event_columns.columns(self._table, payloads, robot, MAX_PAYLOAD_BYTES, MAX_EVENTS_PER_MESSAGE)
        if parsed is None:
            return None
        return EventColumns(*(np.frombuffer(column, dtype=np.int64) for column in parsed))
