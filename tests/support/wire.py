"""Messages as an agent receives them: encoded, then read back through `protocol.inbound`."""

from __future__ import annotations

from typing import Any

from protocol import inbound, keys, messages


def received_estimate(message: dict[str, Any]) -> inbound.PiTildeEstimate:
    """A robot's pi_tilde message dict, as the supervisor agent hands it to its core."""
    estimate = inbound.read(keys.estimate(message["robot"], "pi_tilde"), messages.encode("pi_tilde", message))
    assert isinstance(estimate, inbound.PiTildeEstimate)
    return estimate
