"""The seed's two stopping rules, tracked event by event.

Rule 1, Gaussian (eqs. 21–23). We want P{|π̃̂_ij − π̃_ij| ≥ ε} ≤ λ. The quantile is the two-sided
one for confidence 1 − λ, z = Φ⁻¹(1 − λ/2) (reading ξ⁻¹(λ) literally gives N ≈ 10 for ε = 0.01;
see shared/notes/statistics.md). Per state q_i, counted in visits N_i:
- plug-in bound (eq. 22): N_b,i = ⌈(z/ε)² max_j π̃̂_ij (1 − π̃̂_ij)⌉, from the current estimate;
- conservative bound (eq. 23): N_b = ⌈z² / (4ε²)⌉, since π̃(1 − π̃) ≤ 1/4. This is the one with a
  guarantee whatever π̃ is, so a state "meets" rule 1 at the event that brings it N_b visits.
A state never visited has no estimate: it is reported as such, never as met.

The paper's bound is per element: each π̃_ij is within ε with probability 1 − λ, but all the
elements of a row at once are not (a row of 5 events: 93.5 % at λ = 0.05). Rule 1 **per row**
asks that every element of the row be within ε at once, with probability 1 − λ: Bonferroni over
the row's m events, z_m = Φ⁻¹(1 − λ/(2m)), N_row = ⌈z_m² / (4ε²)⌉ (a row of one or two events needs
no more than N_b: its two errors are the same). It is met at the event that brings the row N_row
visits.

"Met overall" is over the states that recur: those in a closed class of the graph of the
transitions observed (from each, every observed path can come back). A transient state, such as
the Pioneer's q0, visited once per mission, would keep the rule unmet for ever; it is listed apart.

Rule 2, Perron–Frobenius (eqs. 24–26). With p_i(k) = N_i/Σ_j N_j and P(k) the empirical
stochastic matrix, the residual is r(k) = ‖p(k)(I − P(k))‖₁. The threshold is η/n, and since
r(k) ≤ 1/k is expected, N_stop = Integer(n/η) events is the rule's lower bound. We report the
first event k ≥ N_stop at which r(k) ≤ η/n. Note that p(k)P(k) counts arrivals where p(k) counts
departures, so along one uninterrupted path r(k) is exactly 0 (back at the start state) or 2/k:
the rule is then met by k = 2n/η at the latest. It is cheap and says little; rule 1 is the one
that bounds the error.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.special import ndtri

from estimator.batch import SMALL_BATCH
from estimator.columns import Cell
from protocol.errors import InputError
from protocol.plant import Plant

if TYPE_CHECKING:
    from estimator.columns import Columns


@dataclass(frozen=True)
class StoppingConfig:
    """ε and λ of rule 1, η of rule 2."""

    epsilon: float = 0.05
    lam: float = 0.05
    eta: float = 0.01

    def __post_init__(self) -> None:
        for name in ("epsilon", "lam", "eta"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 < value < 1.0):
                raise InputError(f"{name} must lie in (0, 1), got {value!r}")

    @property
    def z(self) -> float:
        """Φ⁻¹(1 − λ/2), the two-sided Gaussian quantile for confidence 1 − λ."""
        return float(ndtri(1.0 - self.lam / 2.0))


def conservative_bound(config: StoppingConfig) -> int:
    """Eq. 23: visits per state that suffice for every π̃ (N_b = ⌈z²/(4ε²)⌉)."""
    return math.ceil(config.z**2 / (4.0 * config.epsilon**2) - 1e-9)


def row_bounds(plant: Plant, config: StoppingConfig) -> np.ndarray:
    """Rule 1 per row: the visits per state that bring all its m elements within ε at once (Bonferroni
    over the m events, z = Φ⁻¹(1 − λ/(2m)); one or two events: N_b)."""
    events = plant.defined.sum(axis=1)
    shares = np.where(events > 2, events, 1)
    z = ndtri(1.0 - config.lam / (2.0 * shares))
    return np.ceil(z**2 / (4.0 * config.epsilon**2) - 1e-9).astype(np.int64)


def recurrent_states(plant: Plant, counts: np.ndarray) -> np.ndarray:
    """The states in a closed class of the graph of observed transitions (counts n×m > 0).

    The answer depends only on which transitions were seen, which changes a few times in a run while
    the status asks after every estimate, so it is remembered per plant and pattern (the graph search
    costs some 0.3 ms, the look-up a microsecond)."""
    seen = plant.defined & (np.asarray(counts) > 0)
    visited = np.asarray(counts).sum(axis=1) > 0
    delta = plant.delta
    found = _recurrent(delta.dtype.str, delta.shape, delta.tobytes(), seen.tobytes(), visited.tobytes())
    return np.frombuffer(found, dtype=bool).copy()


@functools.lru_cache(maxsize=1024)
def _recurrent(
    dtype: str, shape: tuple[int, ...], delta_bytes: bytes, seen_bytes: bytes, visited_bytes: bytes
) -> bytes:
    delta = np.frombuffer(delta_bytes, dtype=dtype).reshape(shape)
    rows, cols = np.nonzero(np.frombuffer(seen_bytes, dtype=bool).reshape(shape))
    n = shape[0]
    graph = sp.csr_matrix((np.ones(len(rows)), (rows, delta[rows, cols])), shape=(n, n))
    _, label = connected_components(graph, directed=True, connection="strong")
    leaves = label[rows] != label[delta[rows, cols]]  # a transition out of its class
    open_classes = np.unique(label[rows[leaves]])
    visited = np.frombuffer(visited_bytes, dtype=bool)
    return (visited & ~np.isin(label, open_classes)).tobytes()


def plugin_bounds(pi_tilde: np.ndarray, config: StoppingConfig) -> np.ndarray:
    """Eq. 22 per state, with π̃ given (the estimate, or the truth): the max over its events."""
    variance = (pi_tilde * (1.0 - pi_tilde)).max(axis=1) if pi_tilde.shape[1] else np.zeros(len(pi_tilde))
    return np.ceil((config.z / config.epsilon) ** 2 * variance - 1e-9).astype(np.int64)


def perron_frobenius_n_stop(n_states: int, config: StoppingConfig) -> int:
    """Eq. 26: N_stop = Integer(n/η)."""
    return math.ceil(n_states / config.eta - 1e-9)


class StoppingMonitor:
    """Follows both rules through a stream of events, giving the exact event index of each.

    Event indices count from 1 over everything this monitor has seen.
    """

    n_events = Cell("_counters", 0)
    pf_met_at = Cell("_counters", 1)  # 0: not yet

    def __init__(self, plant: Plant, config: StoppingConfig) -> None:
        self.plant = plant
        self.config = config
        self.n_required = conservative_bound(config)
        self.row_required = row_bounds(plant, config)
        self.n_stop = perron_frobenius_n_stop(plant.n_states, config)
        self.visits = np.zeros(plant.n_states, dtype=np.int64)
        self.gaussian_met_at = np.zeros(plant.n_states, dtype=np.int64)  # 0: not yet
        self.row_met_at = np.zeros(plant.n_states, dtype=np.int64)
        self.imbalance = np.zeros(plant.n_states, dtype=np.int64)  # departures − arrivals
        self._counters = np.zeros(2, dtype=np.int64)  # events seen, rule 2 met at (0: not yet)
        self._delta: list[list[int]] | None = None  # δ and the row bounds as lists, for `observe_few`
        self._rows: list[int] = []

    def bind(self, columns: Columns, slot: int) -> None:
        """Keep this monitor's progress in slot `slot` of `columns` (see `estimator.columns`)."""
        for name in ("visits", "gaussian_met_at", "row_met_at", "imbalance"):
            view = getattr(columns, name)[slot]
            view[...] = getattr(self, name)
            setattr(self, name, view)
        view = columns.monitor[slot]
        view[...] = self._counters
        self._counters = view

    def observe(self, states: np.ndarray, events: np.ndarray) -> None:
        """Take a batch of events (already validated by the estimator)."""
        states = np.asarray(states, dtype=np.int64)
        if len(states) <= SMALL_BATCH:
            self.observe_few(states.tolist(), np.asarray(events, dtype=np.int64).tolist())
            return
        targets = self.plant.delta[states, np.asarray(events, dtype=np.int64)]
        self._gaussian(states)
        self._perron_frobenius(states, targets)
        self.n_events += len(states)

    def observe_few(self, states: list[int], events: list[int]) -> None:
        """The same as `observe`, event by event in Python, for a batch of a few events (a shard's
        usual one: one robot's events of one tick), where numpy's fixed costs per call dominate. A
        state meets a bound at the visit that brings its count to it: visits grow by one."""
        if self._delta is None:
            self._delta, self._rows = self.plant.delta.tolist(), self.row_required.tolist()
        visits, required, rows, delta = self.visits, self.n_required, self._rows, self._delta
        imbalance, met_at, n_events = self.imbalance, self.pf_met_at, self.n_events
        norm = 0 if met_at else int(np.abs(imbalance).sum())
        threshold = self.config.eta / self.plant.n_states + 1e-15
        for k, (state, event) in enumerate(zip(states, events, strict=True)):
            index = n_events + k + 1
            seen = int(visits[state]) + 1
            visits[state] = seen
            if seen == required:
                self.gaussian_met_at[state] = index
            if seen == rows[state]:
                self.row_met_at[state] = index
            target = delta[state][event]
            if state != target:  # a self-loop departs and arrives: it changes nothing
                out, into = int(imbalance[state]), int(imbalance[target])
                imbalance[state], imbalance[target] = out + 1, into - 1
                if not met_at:
                    norm += abs(out + 1) - abs(out) + abs(into - 1) - abs(into)
            if not met_at and index >= self.n_stop and norm / index <= threshold:
                met_at = index
        self.pf_met_at = met_at
        self.n_events = n_events + len(states)

    def _gaussian(self, states: np.ndarray) -> None:
        before = self.visits.copy()
        self.visits += np.bincount(states, minlength=self.plant.n_states)
        order = np.argsort(states, kind="stable")
        for required, met_at in (
            (np.full(len(before), self.n_required), self.gaussian_met_at),
            (self.row_required, self.row_met_at),
        ):
            crossing = ((before < required) & (self.visits >= required)).nonzero()[0]
            if len(crossing):
                starts = np.searchsorted(states[order], crossing)
                nth = starts + (required[crossing] - before[crossing]) - 1
                met_at[crossing] = self.n_events + order[nth] + 1

    def _perron_frobenius(self, states: np.ndarray, targets: np.ndarray) -> None:
        """Each event moves the imbalance of its state (+1, a departure) and of its target (−1, an
        arrival). Until the rule is met its test needs the norm after every event: a scalar walk, which
        costs a microsecond an event for the first few thousand events of a robot, where numpy's fixed
        costs per batch dominated the latency of single events. Once met, only the imbalance moves on."""
        n = self.plant.n_states
        if self.pf_met_at:
            self.imbalance += np.bincount(states, minlength=n) - np.bincount(targets, minlength=n)
            return
        imbalance = self.imbalance.tolist()
        norm = sum(map(abs, imbalance))
        threshold = self.config.eta / n + 1e-15
        index, met_at = self.n_events, 0
        for state, target in zip(states.tolist(), targets.tolist(), strict=True):
            index += 1
            if state != target:  # a self-loop departs and arrives: it changes nothing
                for j, sign in ((state, 1), (target, -1)):
                    norm += abs(imbalance[j] + sign) - abs(imbalance[j])
                    imbalance[j] += sign
            if not met_at and index >= self.n_stop and norm / index <= threshold:
                met_at = index
        self.imbalance[:] = imbalance
        self.pf_met_at = met_at

    @property
    def pf_residual(self) -> float:
        """r(k) = ‖p(k)(I − P(k))‖₁ after the latest event."""
        return float(np.abs(self.imbalance).sum() / self.n_events) if self.n_events else 0.0

    def state(self) -> dict[str, Any]:
        """What a checkpoint needs to restore this monitor exactly."""
        return {
            "visits": self.visits.tolist(),
            "gaussian_met_at": self.gaussian_met_at.tolist(),
            "row_met_at": self.row_met_at.tolist(),
            "imbalance": self.imbalance.tolist(),
            "n_events": self.n_events,
            "pf_met_at": self.pf_met_at,
        }

    def restore(self, state: dict[str, Any]) -> None:
        """From `state()`. A checkpoint from before rule 1 per row lacks its events: a row that had its
        visits then is marked met at the checkpoint's last event, the latest it can have been."""
        n_events = int(state["n_events"])
        visits = np.array(state["visits"], dtype=np.int64)
        late = np.where(visits >= self.row_required, n_events, 0)
        for name in ("visits", "gaussian_met_at", "row_met_at", "imbalance"):
            value = np.array(state.get(name, late), dtype=np.int64)
            if value.shape != (self.plant.n_states,):
                raise InputError(f"checkpoint: {name} has shape {value.shape}, plant needs ({self.plant.n_states},)")
            getattr(self, name)[...] = value
        self.n_events = n_events
        self.pf_met_at = int(state["pf_met_at"])


def stopping_report(
    monitor: StoppingMonitor, pi_tilde_hat: np.ndarray, counts: np.ndarray | None = None
) -> dict[str, Any]:
    """Both rules, per state and overall, as `lmid identify --json` and the status key publish them.
    `counts` (n×m) gives the observed transitions that decide which states recur (by default, those
    of π̃̂ > 0)."""
    plant, config = monitor.plant, monitor.config
    visited = monitor.visits > 0
    plugin = plugin_bounds(pi_tilde_hat, config)
    seen = pi_tilde_hat * visited[:, None] if counts is None else counts
    recurrent = recurrent_states(plant, seen)
    per_state = [
        {
            "state": name,
            "visits": int(monitor.visits[i]),
            "plugin_bound": int(plugin[i]) if visited[i] else None,
            "met_at": int(monitor.gaussian_met_at[i]) or None,
        }
        for i, name in enumerate(plant.state_names)
    ]
    rows = [
        {
            "state": name,
            "events": int(plant.defined[i].sum()),
            "required": int(monitor.row_required[i]),
            "met_at": int(monitor.row_met_at[i]) or None,
        }
        for i, name in enumerate(plant.state_names)
    ]
    names = np.array(plant.state_names)
    return {
        "gaussian": {
            "epsilon": config.epsilon,
            "lambda": config.lam,
            "n_required": monitor.n_required,
            "per_state": per_state,
            **_overall(monitor.gaussian_met_at, recurrent, names),
            "transient": names[visited & ~recurrent].tolist(),
            "never_visited": names[~visited].tolist(),
            "row": {"per_state": rows, **_overall(monitor.row_met_at, recurrent, names)},
        },
        "perron_frobenius": {
            "eta": config.eta,
            "n_stop": monitor.n_stop,
            "met_at": monitor.pf_met_at or None,
            "residual": monitor.pf_residual,
        },
    }


def _overall(met_at: np.ndarray, recurrent: np.ndarray, names: np.ndarray) -> dict[str, Any]:
    """Met overall (the latest event of the recurrent states', once all are met), and those still short."""
    waiting = recurrent & (met_at == 0)
    done = recurrent.any() and not waiting.any()
    return {"met_at": int(met_at[recurrent].max()) if done else None, "waiting": names[waiting].tolist()}
