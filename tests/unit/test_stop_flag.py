"""The stop flag an agent's main loop watches: a signal sets it however the main thread is busy."""

import subprocess
import sys
import textwrap

from agents.common.runtime import StopFlag

# The main thread holds the lock inside the flag's threading.Event (as it does, briefly, in every
# Event.wait and Event.set) when SIGTERM arrives twice; the handler runs right there, in that thread.
SIGNAL_WHILE_THE_EVENT_IS_LOCKED = textwrap.dedent("""
    import os, signal
    from agents.common.runtime import StopFlag
    stop = StopFlag().install()
    with stop.event._cond:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        handled = sum(range(1000))  # bytecodes: the handlers run here
    stop.wait(None)
    print("stopped", stop.is_set())
""")


def test_a_signal_that_lands_while_the_flag_is_locked_still_stops_the_agent():
    """A handler that set the Event would wait for the lock its own thread holds: a hang (a router
    whose parent had died was found so, stuck in `Event.set`, after 30 s)."""
    done = subprocess.run((sys.executable, "-c", SIGNAL_WHILE_THE_EVENT_IS_LOCKED), capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["stopped", "True"]


def test_set_from_another_thread_and_a_timed_wait():
    stop = StopFlag()
    stop.wait(0.01)
    assert not stop.is_set()
    stop.set()
    assert stop.is_set()
    stop.wait(None)  # returns at once
