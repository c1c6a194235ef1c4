"""The named errors of lmid, in one place.

Every error a user can cause derives from `LmidError`; the CLI turns those into one line on
stderr and exit code 2. Messages say what is wrong and, where it helps, what to do next.
"""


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
