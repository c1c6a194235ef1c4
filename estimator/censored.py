"""Open-loop event probabilities from events observed under changing policies.

Under a policy that disables the events D at state q_i, an enabled event e is seen with
probability p_e / Σ_{f∉D} p_f: the open-loop row, conditioned on "not disabled". Counting those
events naively biases Π̃ toward the enabled ones, and the policy built on it can oscillate.

With observations grouped by the enabled set S_k they happened under (counts n_ke), the
log-likelihood Σ_k Σ_{e∈S_k} n_ke log(p_e / Σ_{f∈S_k} p_f) is a Luce choice model. Its maximum is
reached by the minorise–maximise iteration (Hunter 2004, Ann. Statist. 32)

    p_e ← W_e / Σ_k N_k [e ∈ S_k] / Σ_{f∈S_k} p_f,    W_e = Σ_k n_ke,  N_k = Σ_e n_ke,

which raises the likelihood at every step. A row seen under one enabled set only is the plain
frequency n/N, so the paper's estimator is the special case with no supervision.

What the data identify (`identify_row`): join two events when some group with data had both
enabled. Within a connected part of that graph the ratios are identified, since each group's
likelihood involves one part only; the split of the row's mass between parts is not, and the
likelihood is flat along it. So:
- an event never enabled in a group with data ("disabled_throughout") is a part of its own;
- if the graph has more than one part, every event of the row is unidentified in absolute terms
  ("disconnected"), however sure its ratio to the others of its part.
`identify_row` then fills what the data leave open with the prior: each part gets its share of
the prior's mass, and within a part the MLE's ratios apply. A connected row is the MLE itself.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

MAX_ITERATIONS = 500
REMEMBERED_ROWS = 20_000  # `RowMemory`'s answers kept: a few censored rows of each of thousands of robots
TOLERANCE = 1e-12
DISABLED_THROUGHOUT, DISCONNECTED = "disabled_throughout", "disconnected"


def open_loop_row(enabled: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MLE of one row. `enabled` and `counts` are k×m (one line per group); returns (p, unidentified)."""
    enabled = np.asarray(enabled, dtype=bool)
    counts = np.asarray(counts, dtype=float)
    totals = counts.sum(axis=1)
    keep = totals > 0
    enabled, counts, totals = enabled[keep], counts[keep], totals[keep]
    m = counts.shape[1]
    if len(counts) == 0:
        return np.zeros(m), np.zeros(m, dtype=bool)
    seen_enabled = enabled.any(axis=0)
    wins = counts.sum(axis=0)
    if len(counts) == 1 or (enabled == enabled[0]).all():
        return wins / wins.sum(), np.logical_not(seen_enabled)
    p = np.where(seen_enabled, (wins + 1.0) / (wins + 1.0).sum(), 0.0)
    for _ in range(MAX_ITERATIONS):
        mass = (enabled * p).sum(axis=1)
        exposure = (enabled * (totals / mass)[:, None]).sum(axis=0)
        new = np.divide(wins, exposure, out=np.zeros(m), where=exposure > 0)
        new /= new.sum()
        if np.abs(new - p).max() < TOLERANCE:
            p = new
            break
        p = new
    return p, np.logical_not(seen_enabled)


def parts(enabled: np.ndarray, counts: np.ndarray, defined: np.ndarray) -> np.ndarray:
    """Per event, the label of its part of the enabled-set graph (−1 if undefined). Labels are the
    smallest event index of the part; an event never enabled in a group with data is alone."""
    enabled = np.asarray(enabled, dtype=bool) & np.asarray(defined, dtype=bool)
    label = np.where(defined, np.arange(len(defined)), -1)
    for group in enabled[np.asarray(counts).sum(axis=1) > 0]:
        joined = np.flatnonzero(group)
        if len(joined) < 2:
            continue
        merged = np.isin(label, label[joined])
        label[merged] = label[merged].min()
    return label


def identify_row(
    enabled: np.ndarray, counts: np.ndarray, defined: np.ndarray, prior: np.ndarray
) -> tuple[np.ndarray, list[str]]:
    """(p, reason per event) of one row: the MLE where the data identify it, the prior's split between
    the graph's parts where they do not (see the module's docstring); reason "" when identified."""
    p, never = open_loop_row(enabled, counts)
    label = parts(enabled, counts, defined)
    kinds = np.unique(label[label >= 0])
    if len(kinds) <= 1:
        return p, [""] * len(p)
    prior = np.where(defined, np.asarray(prior, dtype=float), 0.0)
    prior_total = prior.sum()
    out = np.zeros(len(p))
    for part in kinds:
        members = label == part
        share = prior[members].sum() / prior_total if prior_total > 0 else members.sum() / defined.sum()
        within = p[members].sum()
        out[members] = share * (p[members] / within if within > 0 else 1.0 / members.sum())
    reasons = [
        DISABLED_THROUGHOUT if never[j] and defined[j] else DISCONNECTED if defined[j] else "" for j in range(len(p))
    ]
    return out, reasons


class RowMemory:
    """`identify_row`, remembered by its inputs. A shard publishes a robot's estimate some ten times a
    second, and a censored row's counts change only when the robot visits that state: most calls
    ask what was asked before. The key is the inputs' bytes, so an answer is returned only for the
    very inputs it was computed from, and is the same bits; the least recently used are forgotten."""

    def __init__(self, size: int = REMEMBERED_ROWS) -> None:
        self.size = size
        self.answers: OrderedDict[bytes, tuple[np.ndarray, list[str]]] = OrderedDict()

    def identify(
        self, enabled: np.ndarray, counts: np.ndarray, defined: np.ndarray, prior: np.ndarray
    ) -> tuple[np.ndarray, list[str]]:
        enabled, counts = np.ascontiguousarray(enabled, dtype=bool), np.ascontiguousarray(counts, dtype=np.int64)
        key = b"".join((enabled.tobytes(), counts.tobytes(), np.asarray(defined, dtype=bool).tobytes(),
                        np.asarray(prior, dtype=float).tobytes(), len(counts).to_bytes(4, "little")))  # fmt: skip
        answer = self.answers.get(key)
        if answer is None:
            answer = self.answers[key] = identify_row(enabled, counts, defined, prior)
            if len(self.answers) > self.size:
                self.answers.popitem(last=False)
        else:
            self.answers.move_to_end(key)
        return answer[0].copy(), list(answer[1])
