"""Types of the compiled parser in `_event_columns.c`; `protocol.event_columns` is its interface."""

from typing import Any

def table(states: list[str], events: list[str], delta: bytes, version: int) -> Any: ...
def columns(
    table: Any, payloads: list[bytes], robot: str, max_payload_bytes: int, max_events_per_message: int
) -> bytes | None: ...  # seq, state, event, policy: int64 columns one after the other
