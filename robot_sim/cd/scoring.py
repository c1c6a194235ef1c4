"""How clean a tracker's find/lost events are, against the simulator's ground truth.

The truth for a kind is "visible": some target of the kind is in the camera's field of view, not
hidden, and within `truth_range_m`. A find event is genuine when it is the first within a visible
spell (or within `tolerance_s` after the spell ends), and a lost event when it follows a find
within a spell and comes once nothing is visible; every other event is spurious — the
flicker between "find" and "lost" that noise causes. The detection delay is the time from the
start of a visible spell to its genuine find.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Score:
    events: int
    spurious: int
    spells: int  # visible spells
    found: int  # spells with a genuine find
    mean_delay_s: float

    @property
    def spurious_per_spell(self) -> float:
        return self.spurious / max(1, self.spells)


def score(times: np.ndarray, truth: np.ndarray, confirmed: np.ndarray, tolerance_s: float = 1.0) -> Score:
    """`truth[k]`, `confirmed[k]`: booleans at camera frame `times[k]`."""
    truth, confirmed = np.asarray(truth, bool), np.asarray(confirmed, bool)
    starts = np.flatnonzero(truth & ~np.r_[False, truth[:-1]])
    ends = np.flatnonzero(~truth & np.r_[False, truth[:-1]])  # the first frame after each spell
    changes = np.flatnonzero(confirmed != np.r_[False, confirmed[:-1]])
    spurious, delays = 0, []
    credited: set[int] = set()
    last_spell: int | None = None  # the spell the latest find belongs to
    for k in changes.tolist():
        if confirmed[k]:  # a find: genuine if it is the first of its spell
            spell = last_spell = _spell_of(starts, ends, k, times, tolerance_s)
            if spell is not None and spell not in credited:
                credited.add(spell)
                delays.append(times[k] - times[starts[spell]])
            else:
                spurious += 1
        elif last_spell is None or truth[k]:  # a lost is genuine once a real target is out of sight
            spurious += 1
    delay = float(np.mean(delays)) if delays else float("nan")
    return Score(len(changes), spurious, len(starts), len(credited), delay)


def _spell_of(starts: np.ndarray, ends: np.ndarray, k: int, times: np.ndarray, tolerance_s: float) -> int | None:
    """The visible spell frame k lies in, or that ended at most `tolerance_s` before it."""
    i = int(np.searchsorted(starts, k, side="right")) - 1
    if i < 0:
        return None
    end = ends[ends > starts[i]]
    if end.size == 0 or k < end[0] or times[k] - times[end[0]] <= tolerance_s:
        return i
    return None
