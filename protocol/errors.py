"""The named errors of lmid, in one place.

Every error a user can cause derives from `LmidError`; the CLI turns those into one line on
stderr and exit code 2. Messages say what is wrong and, where it helps, what to do next.

Input from the wire is refused with `Rejected(reason, detail)`: `reason` is one word of `Reason`,
the vocabulary that diagnostics count by, and `detail` says what exactly was wrong. Agents catch
`Rejected` once per input and report its two fields; nobody parses an error message back.
"""

from __future__ import annotations

from enum import StrEnum


class LmidError(Exception):
    """Base of every error lmid raises on purpose."""


class PlantError(LmidError):
    """A plant model is malformed: the message names the offending entry."""


class PlantWarning(UserWarning):
    """A plant model is valid but suspicious, e.g. it has unreachable states."""


class InputError(LmidError):
    """A value given by the user (a number, a matrix, a file) is unusable."""


class SolverError(LmidError):
    """A numerical routine could not produce a result within its guarantees."""


class Reason(StrEnum):
    """Why an input was refused: the words diagnostics count by."""

    # the payload itself
    OVERSIZED = "oversized"
    NOT_MSGPACK = "not_msgpack"
    NOT_A_MAP = "not_a_map"
    VERSION = "version"
    MISSING_FIELD = "missing_field"
    BAD_FIELD = "bad_field"
    NAN = "nan"
    # the key it came on
    BAD_KEY = "bad_key"
    WRONG_ROBOT = "wrong_robot"
    WRONG_GENERATOR = "wrong_generator"  # a batch entry for a robot that is not its generator's
    BAD_QUERY = "bad_query"
    # its meaning for the plant
    UNKNOWN_STATE = "unknown_state"
    UNKNOWN_EVENT = "unknown_event"
    NO_TRANSITION = "no_transition"
    UNCONTROLLABLE = "uncontrollable"
    PLANT_MISMATCH = "plant_mismatch"
    BAD_PLANT = "bad_plant"
    # its place in a robot's sequence
    SEQ_NOT_INCREASING = "seq_not_increasing"
    SEQ_TOO_FAR = "seq_too_far"
    SEQ_REUSED = "seq_reused"
    STALE_COMMAND = "stale_command"
    # robots the estimator will not count (yet)
    UNVERIFIED_ROBOT = "unverified_robot"
    TOO_MANY_ROBOTS = "too_many_robots"
    # policies the robot will not apply
    POLICY_BLOCKS = "policy_blocks"
    # not refusals, but counted beside them
    DRIFT = "drift"
    GAP = "gap"
    CHECKPOINT = "checkpoint"  # a checkpoint not used (recounted from the logs), or one that cannot be written
    LOG_UNWRITABLE = "log_unwritable"  # the event generator cannot write a robot's log: it takes no reports
    BEHIND = "behind"  # a robot stays behind its head while its event generator answers
    HEAD_NOT_IN_LOG = "head_not_in_log"  # a head the log does not bear out, nor the generator's latest: dropped


class Rejected(LmidError):
    """An input refused for `reason`; `detail` says what was wrong with it."""

    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = Reason(reason)
        self.detail = detail
