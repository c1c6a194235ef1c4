"""Spec-constrained μ-optimal supervision: the best supervisor by the language measure among those
that enforce a specification.

The two halves of supervisory control that no reference combines:
- Ramadge–Wonham: given a plant G and a specification automaton S, the **supremal controllable
  sublanguage** K = sup C(L(G) ∩ L(S)) is the largest behaviour a supervisor can enforce that never
  leaves the spec, disabling only controllable events. libFAUDES computes it (`SupCon`).
- Fu–Ray–Lagoa (`supervisor.optimal`): the supervisor whose closed loop has the largest language
  measure μ = (I − Π)⁻¹χ, with no spec.

What is computed, precisely:
1. **The spec.** S is a deterministic automaton over some of the plant's events. An event of the
   plant that S does not name is unconstrained: it self-loops at every spec state (S is lifted to
   the plant's alphabet, as synthesis requires). Every plant state is marked (lmid plants have no
   marking), so L_m(G) = L(G); S's marking is its own. When S marks every state, K is the supremal
   controllable sublanguage of the prefix-closed L(G) ∩ L(S); when it marks only some, `SupCon`
   makes K nonblocking too (from every string of K a marked spec state stays reachable).
2. **The product.** K is realised by an automaton whose states are pairs (q, s) of a plant state and
   a spec state, reached from (q₀, s₀) by the same strings (checked here by running G and S along
   K; a realisation that is not such a refinement is an error). It is a DFSA in lmid's sense, with
   **χ carried over** from the plant, χ(q, s) = χ(q), θ(q, s) = θ(q), and π̃((q, s), σ) = π̃(q, σ)
   for each event K enables there. The events the plant could do at q but K removes at (q, s) are
   the spec's disablings: all controllable (checked). Their π̃ leaves the row unrenormalised, which is
   how lmid's supervisors disable events, so the product's μ is the measure of K itself.
3. **Restricted FRL.** `supervisor.optimal.synthesize` on the product: it may further disable any
   controllable event K enables, never enable one K removes. It returns the state-feedback policy on
   the product whose closed-loop μ is elementwise the largest, the smallest disabled set among those.

Why it is optimal: a supervisor that enforces S closes the loop on a prefix-closed controllable
sublanguage M ⊆ L(G) ∩ L(S), hence M ⊆ K (K is supremal). At a string of M, the events it removes
relative to K are controllable (an uncontrollable one would make M uncontrollable, since K ⊆ L(G)).
So M is K with controllable events disabled after some strings: a policy with memory on K's
automaton. The measure of what follows a string depends only on the product state it reaches
(the same continuations, costs and χ), so, by the principle of optimality with ‖Π‖∞ < 1, a
stationary policy on product states does as well as any policy with memory, and FRL finds the best
stationary one. Hence μ(q₀, s₀) is the largest measure of any supervisor that enforces S.
What it is not: with a spec that marks only some states, the FRL step may disable events K needs to
stay nonblocking; the solution says whether its closed loop is still nonblocking (`nonblocking`).
And the policy needs the spec's state as memory: it is a policy on (q, s), not on q alone, so it is
an offline analysis (`lmid solve --spec`), not one the live supervisor deploys.

libFAUDES is imported only here, when a spec is solved (it takes seconds to load).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol.errors import LmidError, SolverError
from protocol.gen_format import Generator, gen_text, read_gen
from protocol.plant import Event, Plant, State
from supervisor.optimal import Policy, synthesize


class SpecError(LmidError):
    """A specification lmid cannot use with this plant, or one that admits no supervisor."""


@dataclass(frozen=True)
class Spec:
    """A deterministic automaton over plant events: `delta[(s, event)] = s'`, indices into `states`."""

    name: str
    states: tuple[str, ...]
    events: frozenset[str]
    delta: dict[tuple[int, str], int]
    initial: int
    marked: frozenset[int]

    def step(self, s: int, event: str) -> int | None:
        """The spec state after `event` (an event the spec does not name leaves it where it is)."""
        return self.delta.get((s, event)) if event in self.events else s


def spec_from_generator(generator: Generator, plant: Plant, source: str) -> Spec:
    """A spec from a parsed `.gen` file: one initial state, deterministic, only the plant's events."""
    unknown = sorted(set(generator.events) - set(plant.event_names))
    if unknown:
        raise SpecError(f"{source}: events {unknown} are not events of plant {plant.name!r}")
    if len(generator.initial) != 1:
        raise SpecError(f"{source}: a spec needs one initial state, it names {len(generator.initial)}")
    index = {name: k for k, name in enumerate(generator.states)}
    delta: dict[tuple[int, str], int] = {}
    for src, event, dst in generator.transitions:
        if (index[src], event) in delta and delta[(index[src], event)] != index[dst]:
            raise SpecError(f"{source}: the spec is not deterministic at {src} --{event}-->")
        delta[(index[src], event)] = index[dst]
    return Spec(
        generator.name,
        generator.states,
        frozenset(generator.events),
        delta,
        index[generator.initial[0]],
        frozenset(index[s] for s in generator.marked),
    )


@dataclass(frozen=True)
class SpecSolution:
    """Both answers: the supremal controllable sublanguage, and the μ-optimal supervisor within it."""

    product: Plant  # K's automaton as a DFSA: states "q|s", χ carried over, nominal π̃ = π̃(q, σ) where K allows σ
    pairs: np.ndarray  # per product state: (plant state index, spec state index)
    pi_tilde: np.ndarray  # the product's π̃ (0 where K removes an event)
    spec_disabled: np.ndarray  # product n×m: the events the plant could do that K removes
    policy: Policy  # restricted FRL on the product: policy.mu_open is μ under K alone
    nonblocking: bool  # whether a marked spec state stays reachable in the closed loop
    seconds: dict[str, float]  # time spent: supcon (libFAUDES), product, frl, nonblocking (the check)

    @property
    def mu_supcon(self) -> float:
        """μ at the initial state under K, the most permissive supervisor that enforces the spec."""
        return float(self.policy.mu_open[0])

    @property
    def mu_optimal(self) -> float:
        return float(self.policy.mu[0])


def solve_with_spec(plant: Plant, pi_tilde: np.ndarray, spec: Spec) -> SpecSolution:
    """sup C with libFAUDES, then FRL on its product automaton (see the module's docstring)."""
    started = time.perf_counter()
    supervisor = _supcon(plant, spec)
    supcon_s = time.perf_counter() - started
    started = time.perf_counter()
    pairs, delta = _refinement(plant, spec, supervisor)
    product, pi = _product(plant, spec, pairs, delta, pi_tilde)
    product_s = time.perf_counter() - started
    plant_delta = plant.delta[pairs[:, 0]]
    spec_disabled = (plant_delta >= 0) & (delta < 0)
    bad = spec_disabled & ~plant.controllable[None, :]
    if bad.any():
        i, j = np.argwhere(bad)[0]
        where = f"{plant.event_names[j]} at {product.state_names[i]}"
        raise SolverError(f"libFAUDES's supervisor removes the uncontrollable event {where}")
    started = time.perf_counter()
    policy = synthesize(product, pi)
    frl_s = time.perf_counter() - started
    started = time.perf_counter()
    enabled = (delta >= 0) & ~policy.disabled
    nonblocking = _nonblocking(delta, enabled, np.array([s in spec.marked for _, s in pairs.tolist()]))
    seconds = {"supcon": supcon_s, "product": product_s, "frl": frl_s, "nonblocking": time.perf_counter() - started}
    return SpecSolution(product, pairs, pi, spec_disabled, policy, nonblocking, seconds)


def _supcon(plant: Plant, spec: Spec) -> tuple[list, list, list]:
    """libFAUDES's SupCon of the plant (every state marked) and the lifted spec: (states, transitions,
    initial states) of its realisation."""
    try:
        import faudes  # slow to load: only when a spec is solved
    except ImportError:
        raise SpecError("solving with a spec needs libFAUDES: pip install 'lmid[faudes]'") from None

    g, e, k = faudes.System(), faudes.System(), faudes.Generator()
    g.FromString(gen_text(plant))
    e.FromString(_lifted_text(plant, spec))
    faudes.SupCon(g, e, k)
    realised = read_gen(k.ToString(), "libFAUDES SupCon")  # text: 10× faster than k.ToLists() at 10⁴ states
    states, transitions, initial = list(realised.states), list(realised.transitions), list(realised.initial)
    if not initial:
        raise SpecError(
            f"spec {spec.name!r} admits no supervisor for plant {plant.name!r}: uncontrollable events lead "
            "out of it from the start"
        )
    return states, transitions, initial


def _lifted_text(plant: Plant, spec: Spec) -> str:
    """The spec as a libFAUDES System over the plant's whole alphabet (self-loops for the events it
    does not name), with states named s0, s1, ... and its own marking."""
    names = [f"s{k}" for k in range(len(spec.states))]
    rows = [
        f"{names[s]} {event} {names[target]}"
        for s in range(len(spec.states))
        for event in plant.event_names
        if (target := spec.step(s, event)) is not None
    ]
    alphabet = [f"{e.name} +C+" if e.controllable else e.name for e in plant.events]
    return "\n".join([
        '<Generator name="spec" ftype="System">', "<Alphabet>", *alphabet, "</Alphabet>",
        "<States>", *names, "</States>", "<TransRel>", *rows, "</TransRel>",
        "<InitStates>", names[spec.initial], "</InitStates>",
        "<MarkedStates>", *(names[s] for s in sorted(spec.marked)), "</MarkedStates>", "</Generator>",
    ])  # fmt: skip


def _refinement(plant: Plant, spec: Spec, supervisor: tuple[list, list, list]) -> tuple[np.ndarray, np.ndarray]:
    """Run G and S along K from its initial state: the (plant, spec) pair of every K state, and K's
    transitions as an n×m array over the product's states (index 0 is K's initial state)."""
    _, transitions, initial = supervisor
    out: dict[object, dict[str, object]] = {}
    for src, event, dst in transitions:
        out.setdefault(src, {})[event] = dst
    order = {initial[0]: 0}
    pairs = [(plant.initial, spec.initial)]
    queue = deque([initial[0]])
    rows: list[list[tuple[int, object]]] = []
    while queue:
        k = queue.popleft()
        q, s = pairs[order[k]]
        row = []
        for event, target in out.get(k, {}).items():
            j = plant.event_index[str(event)]
            pair = (int(plant.delta[q, j]), spec.step(s, str(event)))
            if pair[0] < 0 or pair[1] is None:
                raise SolverError(f"libFAUDES's supervisor allows {event} where the plant or the spec does not")
            if target not in order:
                order[target] = len(pairs)
                pairs.append(pair)  # type: ignore[arg-type]
                queue.append(target)
            elif pairs[order[target]] != pair:
                raise SolverError("libFAUDES's supervisor is not a refinement of plant × spec")
            row.append((j, target))
        rows.append(row)
    delta = np.full((len(pairs), plant.n_events), -1, dtype=np.int64)
    for i, row in enumerate(rows):
        for j, target in row:
            delta[i, j] = order[target]
    return np.array(pairs, dtype=np.int64), delta


def _product(
    plant: Plant, spec: Spec, pairs: np.ndarray, delta: np.ndarray, pi_tilde: np.ndarray
) -> tuple[Plant, np.ndarray]:
    """K's automaton as an lmid DFSA with χ, θ and π̃ carried over from the plant."""
    q = pairs[:, 0]
    names = [f"{plant.state_names[a]}|{spec.states[b]}" for a, b in pairs.tolist()]
    states = tuple(State(name, float(plant.chi[a])) for name, a in zip(names, q.tolist(), strict=True))
    events = tuple(Event(e.name, e.controllable) for e in plant.events)
    pi = np.where(delta >= 0, pi_tilde[q], 0.0)
    product = Plant(f"{plant.name}×{spec.name}", states, events, 0, delta, plant.theta[q].copy(), pi)
    return product, pi


def _nonblocking(delta: np.ndarray, enabled: np.ndarray, marked: np.ndarray) -> bool:
    """Whether every state reachable under `enabled` can still reach a marked one."""
    n = len(delta)
    reach = np.zeros(n, dtype=bool)
    reach[0] = True
    frontier = [0]
    predecessors: list[list[int]] = [[] for _ in range(n)]
    for i, j in np.argwhere(enabled).tolist():
        predecessors[delta[i, j]].append(i)
    while frontier:
        i = frontier.pop()
        for j in np.flatnonzero(enabled[i]):
            t = int(delta[i, j])
            if not reach[t]:
                reach[t] = True
                frontier.append(t)
    good = marked.copy()
    frontier = list(np.flatnonzero(good))
    while frontier:
        t = frontier.pop()
        for i in predecessors[t]:
            if not good[i]:
                good[i] = True
                frontier.append(i)
    return bool(good[reach].all())
