"""The argument parser every `lmid` command uses: a mistake is one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import NoReturn, TypeVar

EXIT_USAGE = 2
Number = TypeVar("Number", int, float)


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _argument(
    text: str, convert: Callable[[str], Number], kind: str, accept: Callable[[Number], bool], bounds: str
) -> Number:
    """`text` as `convert` reads it, if `accept` takes it; else the error argparse prints in one line."""
    try:
        value = convert(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
    if not accept(value):
        raise argparse.ArgumentTypeError(f"expected {bounds}, got {text}")
    return value


def positive_int(text: str) -> int:
    """A count: a whole number from 1."""
    return _argument(text, int, "a whole number", lambda v: v >= 1, "a number >= 1")


MAX_SIMULATED_EVENTS = 10_000_000  # a simulation holds its events in memory: 160 MB at most


def simulated_events(text: str) -> int:
    """How many events to simulate: from 1 to MAX_SIMULATED_EVENTS (more would exhaust the memory, or run
    for hours without a word)."""
    return _argument(
        text, int, "a whole number", lambda v: 1 <= v <= MAX_SIMULATED_EVENTS, f"a number in 1..{MAX_SIMULATED_EVENTS}"
    )


def fraction(text: str) -> float:
    """A probability or tolerance strictly between 0 and 1."""
    return _argument(text, float, "a number", lambda v: 0.0 < v < 1.0, "a number in (0, 1)")


def seed_value(text: str) -> int:
    """A `--seed`: a whole number from 0 (numpy's seed sequences take no negative one)."""
    return _argument(text, int, "a whole number", lambda v: v >= 0, "a seed >= 0")


def seconds(text: str) -> float:
    """A length of time in seconds (`--duration-s`): a positive, finite number."""
    return _argument(
        text, float, "a number of seconds", lambda v: 0.0 < v < float("inf"), "a positive, finite number of seconds"
    )
