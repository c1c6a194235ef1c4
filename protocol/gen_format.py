"""libFAUDES `.gen` files: lmid plants out to the DES tools, and automata in from them.

A `.gen` file is libFAUDES's token format for a generator (an automaton):

    <Generator name="pioneer-2at" ftype="System">
    <Alphabet> s +C+ X a +C+ ... </Alphabet>      % +C+: controllable (a System's event attribute)
    <States> q0 q1 ... </States>                  % names, or indices: 7, <Consecutive> 4 40 </Consecutive>, name#41
    <TransRel> q0 s q1 ... </TransRel>            % state, event, state (names or indices)
    <InitStates> q0 </InitStates>
    <MarkedStates> ... </MarkedStates>
    </Generator>

It holds the DFSA (states, events, controllability, δ, the initial state) but has no place for
χ, θ, π̃ or descriptions: those go in a **sidecar** YAML beside it, `FILE.lmid.yaml`:

    name: pioneer-2at
    description: ...
    theta: 0.05                  # or {state: theta}
    chi: {q0: 0.0, q1: 0.25, ...}
    descriptions: {states: {q0: ...}, events: {s: ...}}
    pi: {q0: {s: 0.95}, ...}     # optional: π̃ per (state, event)

lmid plants have no marking (the language measure weighs every string the plant generates), so an
export marks every state: the marked language is then the generated one, which is what libFAUDES's
synthesis (SupCon) must keep for lmid's meaning. An import ignores the marking.

Import builds the plant through `protocol.plant_io.plant_from_mapping`, so it is validated as
plant files are (and a nondeterministic or incomplete file is refused with the entry named).
libFAUDES reads a state token that is a number as a state index, so lmid exports a state whose
name is a number only as the index it has there (its position, from 1), and an unnamed state
imported gets its index as its name.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import PlantError
from protocol.plant import Plant
from protocol.plant_io import plant_from_mapping, plant_to_mapping, read_structured_file

SIDECAR_SUFFIX = ".lmid.yaml"
SIDECAR_KEYS = {"name", "description", "theta", "chi", "descriptions", "pi"}
_SYMBOL = re.compile(r"[!$&-;=?-~]+")  # printable ASCII without space " # % < >
_TOKEN = re.compile(r'%[^\n]*|<[^>]*>|"[^"]*"|[^\s<"%]+')
_SECTIONS = ("Alphabet", "States", "TransRel", "InitStates", "MarkedStates")


@dataclass(frozen=True)
class Generator:
    """What a `.gen` file says: names in index order, controllable events, δ, initial and marked states."""

    name: str
    states: tuple[str, ...]
    events: tuple[str, ...]
    controllable: frozenset[str]
    transitions: tuple[tuple[str, str, str], ...]
    initial: tuple[str, ...]
    marked: tuple[str, ...]


def sidecar_path(gen_file: Path) -> Path:
    return gen_file.with_suffix(SIDECAR_SUFFIX)


# -- out -----------------------------------------------------------------------------------------


def gen_text(plant: Plant) -> str:
    """The plant's DFSA as a libFAUDES System, every state marked."""
    states = [_state_token(name, k) for k, name in enumerate(plant.state_names, start=1)]
    for event in plant.event_names:
        _check_symbol(event, "event")
    alphabet = [f"{e.name} +C+" if e.controllable else e.name for e in plant.events]
    rows, cols = np.nonzero(plant.defined)
    targets = plant.delta[rows, cols]
    events = plant.event_names
    transitions = [
        f"{states[i]} {events[j]} {states[t]}"
        for i, j, t in zip(rows.tolist(), cols.tolist(), targets.tolist(), strict=True)
    ]
    name = plant.name.replace('"', "'")
    lines = [
        f'<Generator name="{name}" ftype="System">',
        "% written by lmid: chi, theta and pi are in the .lmid.yaml file beside this one;",
        "% every state is marked (lmid plants have no marking: the marked language is the generated one)",
        "<Alphabet>",
        *alphabet,
        "</Alphabet>",
        "<States>",
        *states,
        "</States>",
        "<TransRel>",
        *transitions,
        "</TransRel>",
        "<InitStates>",
        states[plant.initial],
        "</InitStates>",
        "<MarkedStates>",
        *states,
        "</MarkedStates>",
        "</Generator>",
    ]
    return "\n".join(lines) + "\n"


def sidecar(plant: Plant) -> dict[str, Any]:
    """χ, θ, π̃ (where known), the name and the descriptions: what the `.gen` file cannot hold."""
    mapping = plant_to_mapping(plant)
    pi: dict[str, dict[str, float]] = {}
    for t in mapping["transitions"]:
        if "pi" in t:
            pi.setdefault(t["from"], {})[t["event"]] = t["pi"]
    return {
        "name": plant.name,
        "description": plant.description,
        "theta": mapping["theta"],
        "chi": {s.name: s.chi for s in plant.states},
        "descriptions": {
            "states": {s.name: s.description for s in plant.states if s.description},
            "events": {e.name: e.description for e in plant.events if e.description},
        },
        **({"pi": pi} if pi else {}),
    }


def _state_token(name: str, index: int) -> str:
    if name.isdigit():
        if int(name) != index:
            raise PlantError(
                f"state {name!r} is a number, which libFAUDES reads as a state index, but it is state {index}: "
                "rename it to export"
            )
        return name
    return _check_symbol(name, "state")


def _check_symbol(name: str, kind: str) -> str:
    if not _SYMBOL.fullmatch(name) or name.isdigit() or name.startswith("+"):
        raise PlantError(
            f"{kind} {name!r} cannot be a libFAUDES symbol (printable ASCII without spaces, quotes, #, %, < or >, "
            "not a number, not starting with +): rename it to export"
        )
    return name


# -- in ------------------------------------------------------------------------------------------


def read_gen(text: str, source: str) -> Generator:
    """Parse a `.gen` file (the token format libFAUDES writes, old or new header); `PlantError` names
    what it cannot read."""
    tokens = [t for t in _TOKEN.findall(text) if not t.startswith("%")]
    if not tokens or not tokens[0].startswith("<Generator"):
        raise PlantError(f"{source}: not a libFAUDES generator (it must open with <Generator>)")
    name_match = re.search(r'name="([^"]*)"', tokens[0])
    at, name = 1, name_match.group(1) if name_match else ""
    if not name_match and at < len(tokens) and tokens[at].startswith('"'):
        name, at = tokens[at].strip('"'), at + 1  # the old header: <Generator> "name"
    sections: dict[str, list[str]] = {}
    while at < len(tokens) and tokens[at] != "</Generator>":
        tag = tokens[at].strip("<>/").split()[0]
        if tag not in _SECTIONS:
            raise PlantError(f"{source}: unsupported section {tokens[at]!r} (lmid reads {', '.join(_SECTIONS)})")
        if tokens[at].endswith("/>"):  # an empty section, as libFAUDES writes it: <States/>
            sections[tag] = []
            at += 1
            continue
        end = tokens.index(f"</{tag}>", at) if f"</{tag}>" in tokens[at:] else -1
        if end < 0:
            raise PlantError(f"{source}: <{tag}> is never closed")
        sections[tag] = tokens[at + 1 : end]
        at = end + 1
    if at >= len(tokens):
        raise PlantError(f"{source}: </Generator> is missing")
    events, controllable = _alphabet(sections.get("Alphabet", []), source)
    states, by_index = _states(sections.get("States", []), source)
    lookup = {name: name for name in states if not name.isdigit()} | {str(k): n for k, n in by_index.items()}

    def state(token: str, where: str) -> str:
        found = lookup.get(token)
        if found is None:
            raise PlantError(f"{source}: {where}: unknown state {token!r}")
        return found

    rel = sections.get("TransRel", [])
    if len(rel) % 3:
        raise PlantError(f"{source}: <TransRel> must hold triples (state event state), found {len(rel)} tokens")
    transitions = []
    for k in range(0, len(rel), 3):
        src, ev, dst = rel[k : k + 3]
        if ev not in events:
            raise PlantError(f"{source}: transition {src} {ev} {dst}: event {ev!r} is not in the alphabet")
        where = f"transition {src} {ev} {dst}"
        transitions.append((state(src, where), ev, state(dst, where)))
    initial = tuple(state(t, "InitStates") for t in _indexed(sections.get("InitStates", []), source))
    marked = tuple(state(t, "MarkedStates") for t in _indexed(sections.get("MarkedStates", []), source))
    return Generator(name, tuple(states), tuple(events), frozenset(controllable), tuple(transitions), initial, marked)


def _alphabet(tokens: list[str], source: str) -> tuple[list[str], set[str]]:
    events: list[str] = []
    controllable: set[str] = set()
    for token in tokens:
        if token.startswith("+") and token.endswith("+") and len(token) >= 2:
            if not events:
                raise PlantError(f"{source}: <Alphabet> starts with the attribute {token!r}")
            if "C" in token:
                controllable.add(events[-1])
            continue
        events.append(token.strip('"'))
    return events, controllable


def _indexed(tokens: list[str], source: str) -> list[str]:
    """State tokens with <Consecutive> a b </Consecutive> spelled out as indices a..b."""
    out: list[str] = []
    k = 0
    while k < len(tokens):
        if tokens[k] == "<Consecutive>":
            if (
                k + 3 >= len(tokens)
                or tokens[k + 3] != "</Consecutive>"
                or not (tokens[k + 1].isdigit() and tokens[k + 2].isdigit())
            ):
                raise PlantError(f"{source}: <Consecutive> must hold two indices")
            out += [str(i) for i in range(int(tokens[k + 1]), int(tokens[k + 2]) + 1)]
            k += 4
            continue
        out.append(tokens[k].strip('"'))
        k += 1
    return out


def _states(tokens: list[str], source: str) -> tuple[list[str], dict[int, str]]:
    """State names in index order, and index → name (an unnamed state is named by its index)."""
    by_index: dict[int, str] = {}
    last = 0
    for token in _indexed(tokens, source):
        name, _, explicit = token.partition("#")
        if token.startswith("+"):
            raise PlantError(f"{source}: state attributes ({token!r}) are not supported")
        if name.isdigit():
            index, name = int(name), name
        elif explicit:
            if not explicit.isdigit():
                raise PlantError(f"{source}: state {token!r}: the index after # must be a number")
            index = int(explicit)
        else:
            index = last + 1
        if index in by_index:
            raise PlantError(f"{source}: state index {index} is declared twice")
        by_index[index] = name
        last = max(last, index)
    names = [by_index[k] for k in sorted(by_index)]
    if len(set(names)) != len(names):
        raise PlantError(f"{source}: a state name is declared twice")
    return names, by_index


def plant_from_gen(generator: Generator, values: dict[str, Any], pi: dict[str, Any] | None, source: str) -> Plant:
    """A plant from a generator, the sidecar `values` (χ, θ, name, descriptions) and optional π̃ per
    (state, event); validated as plant files are."""
    if len(generator.initial) != 1:
        raise PlantError(f"{source}: an lmid plant has one initial state, the file names {len(generator.initial)}")
    unknown = sorted(set(values) - SIDECAR_KEYS)
    if unknown:
        raise PlantError(f"{source}: unknown keys {unknown} in the values (allowed: {sorted(SIDECAR_KEYS)})")
    for key in ("chi", "theta"):
        if key not in values:
            raise PlantError(f"{source}: the values give no {key} (a .gen file has none: pass --chi FILE)")
    chi = _map(values["chi"], "chi")
    extra = sorted(set(chi) - set(generator.states))
    missing = [s for s in generator.states if s not in chi]
    if extra or missing:
        raise PlantError(f"{source}: chi names unknown states {extra} and misses states {missing}")
    descriptions = _map(values.get("descriptions", {}), "descriptions")
    state_text = _map(descriptions.get("states", {}), "descriptions.states")
    event_text = _map(descriptions.get("events", {}), "descriptions.events")
    costs = _map(pi or {}, "pi")
    for state, row in costs.items():
        for event in _map(row, f"pi.{state}"):
            if not any(t[0] == state and t[1] == event for t in generator.transitions):
                raise PlantError(f"{source}: pi gives {state} --{event}-->, a transition the .gen file lacks")
    mapping = {
        "name": values.get("name") or generator.name or Path(source).stem,
        "description": values.get("description", ""),
        "theta": values["theta"],
        "initial": generator.initial[0],
        "states": [{"name": s, "chi": chi[s], "description": state_text.get(s, "")} for s in generator.states],
        "events": [
            {"name": e, "controllable": e in generator.controllable, "description": event_text.get(e, "")}
            for e in generator.events
        ],
        "transitions": [
            {"from": src, "event": ev, "to": dst, **({"pi": costs[src][ev]} if ev in costs.get(src, {}) else {})}
            for src, ev, dst in generator.transitions
        ],
    }
    return plant_from_mapping(mapping, source=source)


def _map(value: Any, what: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise PlantError(f"{what} must be a mapping, got {type(value).__name__}")
    return value


def read_values(path: Path) -> dict[str, Any]:
    """A sidecar (or a file of χ, θ or π̃ values in its shape)."""
    data = read_structured_file(path)
    return _map(data, str(path))


def load_gen_plant(gen_file: Path, chi_file: Path | None = None, pi_file: Path | None = None) -> Plant:
    """`lmid plant import`: the plant of a `.gen` file, with χ and θ from `chi_file` (default: the
    sidecar beside it) and π̃ from `pi_file` (default: the χ file's own `pi`, if it has one)."""
    try:
        text = gen_file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PlantError(f"cannot read {gen_file}: {exc}") from None
    generator = read_gen(text, str(gen_file))
    if chi_file is not None and not chi_file.is_file():
        raise PlantError(f"--chi {chi_file}: no such file")
    chi_file = chi_file or sidecar_path(gen_file)
    if not chi_file.is_file():
        raise PlantError(f"{gen_file} has no chi or theta: pass --chi FILE (no {chi_file.name} beside it)")
    if pi_file is not None and not pi_file.is_file():
        raise PlantError(f"--pi {pi_file}: no such file")
    values = read_values(chi_file)
    pi = read_values(pi_file).get("pi") if pi_file else values.get("pi")
    if pi_file and pi is None:
        raise PlantError(f"--pi {pi_file}: it has no 'pi' mapping")
    return plant_from_gen(generator, {k: v for k, v in values.items() if k != "pi"}, pi, str(gen_file))
