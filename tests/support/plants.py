"""Small plants for tests and benchmarks."""

from protocol import Event, Plant, State


def split_plant() -> Plant:
    """One state with four events: a and b always enabled, c and d controllable (disabled later)."""
    return Plant.build(
        "split",
        [State("x", 0.1)],
        [Event("a", False), Event("b", False), Event("c", True), Event("d", True)],
        "x",
        [("x", "a", "x", 0.2), ("x", "b", "x", 0.35), ("x", "c", "x", 0.1), ("x", "d", "x", 0.3)],
        theta=0.05,
    )
