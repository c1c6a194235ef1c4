"""How clean a tracker's find/lost events are, against the simulator's ground truth.

Two truths per camera frame: `in_view` (a target of the kind is in the field of view, unhidden,
within the camera's range) and `near` (the same within a shorter range, where every tracker should
report it). Spells of `near` are what must be found.
- A find is genuine when a target is in view and it is the first find of that stretch of being in
  view; a find with nothing in view, or a re-find in the same stretch, is spurious.
- A lost is genuine once no target is near; dropping a target that is near is spurious.
- A spell is found when the tracker is confirmed at some frame of it; its delay is the time from the
  spell's start to the first such frame (zero when the tracker found it earlier, farther away).
Spurious events are the flicker between "find" and "lost" that noise causes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Score:
    events: int
    spurious: int
    spells: int  # spells of `near`
    found: int  # spells the tracker was confirmed in
    mean_delay_s: float


def score(times: np.ndarray, in_view: np.ndarray, near: np.ndarray, confirmed: np.ndarray) -> Score:
    """All arrays are per camera frame at `times`; `near` implies `in_view`."""
    in_view, near, confirmed = (np.asarray(a, bool) for a in (in_view, near, confirmed))
    stretch = np.cumsum(in_view & ~np.r_[False, in_view[:-1]])  # which stretch of being in view
    changes = np.flatnonzero(confirmed != np.r_[False, confirmed[:-1]])
    spurious, credited = 0, set()
    for k in changes.tolist():
        if confirmed[k]:
            genuine = in_view[k] and stretch[k] not in credited
            credited.add(int(stretch[k]))
            spurious += not genuine
        else:
            spurious += bool(near[k])
    edges = np.flatnonzero(np.diff(np.r_[False, near, False].astype(int)))
    delays = []
    for start, end in zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True):
        hits = np.flatnonzero(confirmed[start:end])
        if hits.size:
            delays.append(times[start + hits[0]] - times[start])
    delay = float(np.mean(delays)) if delays else float("nan")
    return Score(len(changes), spurious, len(edges) // 2, len(delays), delay)
