"""Plant files: YAML (or JSON) in one strict shape, and the shipped models.

    name: pioneer-2at
    theta: 0.05                 # or {q0: 0.05, q1: 0.04, ...}, one per state
    initial: q0
    states:
      - {name: q0, chi: 0.0, description: Robot ready for mission}
    events:
      - {name: s, controllable: true, description: Search recognizable target}
    transitions:
      - {from: q0, event: s, to: q1, pi: 0.95}   # pi is optional

Unknown keys are errors, so a misspelt field never passes silently. `load_plant` takes a path
or the name of a model shipped in `protocol/plants/`.
"""

from __future__ import annotations

import hashlib
import json
import re
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from protocol.errors import PlantError
from protocol.plant import Event, Plant, State

_TOP_KEYS = {"name", "description", "theta", "initial", "states", "events", "transitions"}
_STATE_KEYS = {"name", "chi", "description"}
_EVENT_KEYS = {"name", "controllable", "description"}
_TRANSITION_KEYS = {"from", "event", "to", "pi"}


def shipped_plants() -> list[str]:
    """Names of the plant models installed with lmid."""
    folder = resources.files("protocol") / "plants"
    return sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_plant(spec: str | Path) -> Plant:
    """Load a plant from a file path, or by the name of a shipped model."""
    path = Path(spec)
    if path.is_file():
        return plant_from_mapping(read_structured_file(path), source=str(path))
    if str(spec) in shipped_plants():
        text = (resources.files("protocol") / "plants" / f"{spec}.yaml").read_text()
        return plant_from_mapping(_parse(text, "yaml", str(spec)), source=str(spec))
    raise PlantError(
        f"no plant file {str(spec)!r} and no shipped model of that name (shipped: {', '.join(shipped_plants())})"
    )


def read_structured_file(path: Path) -> Any:
    """Parse a YAML or JSON file (by its suffix), raising `PlantError` with the file's name."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PlantError(f"cannot read {path}: {exc}") from exc
    return _parse(text, "json" if path.suffix.lower() == ".json" else "yaml", str(path))


class StrictLoader(yaml.SafeLoader):  # type: ignore[misc]  # PyYAML has no type hints
    """YAML as people write lmid's files: a key written twice is an error (PyYAML keeps the last one
    silently), and `1e-1` is a number, as in YAML 1.2 and JSON (PyYAML's YAML 1.1 wants `1.0e-1`)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if isinstance(key, str | int | float | bool) and key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"the key {key!r} twice", key_node.start_mark)
            seen.add(key)
        mapping: dict[Any, Any] = super().construct_mapping(node, deep)
        return mapping


StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise PlantError(f"the key {key!r} twice")
        out[key] = value
    return out


def load_yaml(text: str) -> Any:
    """YAML by `StrictLoader`."""
    return yaml.load(text, Loader=StrictLoader)


def _parse(text: str, kind: str, source: str) -> Any:
    """Parse JSON or YAML; a syntax error is one line that names the file, the line and the column."""
    try:
        return json.loads(text, object_pairs_hook=_unique_keys) if kind == "json" else load_yaml(text)
    except json.JSONDecodeError as exc:
        raise PlantError(f"{source}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
    except PlantError as exc:
        raise PlantError(f"{source}: not valid JSON: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else source
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise PlantError(f"{where}: not valid YAML: {problem}") from None


def plant_from_mapping(data: Any, source: str = "plant") -> Plant:
    """Build a validated plant from the parsed file contents."""
    top = _mapping(data, source, _TOP_KEYS, required={"name", "theta", "initial", "states", "events", "transitions"})
    states = [_state(entry, k, source) for k, entry in enumerate(_list(top, "states", source))]
    events = [_event(entry, k, source) for k, entry in enumerate(_list(top, "events", source))]
    transitions = [_transition(e, k, source) for k, e in enumerate(_list(top, "transitions", source))]
    theta = top["theta"]
    if isinstance(theta, dict):
        theta = {str(k): _number(v, f"{source}: theta of {k}") for k, v in theta.items()}
    else:
        theta = _number(theta, f"{source}: theta")
    try:
        return Plant.build(
            str(top["name"]),
            states,
            events,
            str(top["initial"]),
            transitions,
            theta,
            description=str(top.get("description", "")),
        )
    except PlantError as exc:
        raise PlantError(f"{source}: {exc}") from exc


def plant_to_mapping(plant: Plant) -> dict[str, Any]:
    """The inverse of `plant_from_mapping`: a dict in the file format (π̃ where known)."""
    theta = plant.theta
    rows, cols = np.nonzero(plant.defined)
    return {
        "name": plant.name,
        "description": plant.description,
        "theta": float(theta[0])
        if np.all(theta == theta[0])
        else dict(zip(plant.state_names, theta.tolist(), strict=True)),
        "initial": plant.state_names[plant.initial],
        "states": [{"name": s.name, "chi": s.chi, "description": s.description} for s in plant.states],
        "events": [
            {"name": e.name, "controllable": e.controllable, "description": e.description} for e in plant.events
        ],
        "transitions": [
            {
                "from": plant.state_names[i],
                "event": plant.event_names[j],
                "to": plant.state_names[plant.delta[i, j]],
                **({} if np.isnan(plant.pi_nominal[i, j]) else {"pi": float(plant.pi_nominal[i, j])}),
            }
            for i, j in zip(rows.tolist(), cols.tolist(), strict=True)
        ],
    }


def _mapping(data: Any, where: str, allowed: set[str], required: set[str]) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise PlantError(f"{where}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(str(k) for k in set(data) - allowed)
    if unknown:
        raise PlantError(f"{where}: unknown keys {unknown} (allowed: {sorted(allowed)})")
    missing = sorted(required - set(data))
    if missing:
        raise PlantError(f"{where}: missing keys {missing}")
    return data


def _list(top: dict[str, Any], key: str, source: str) -> list[Any]:
    value = top[key]
    if not isinstance(value, list):
        raise PlantError(f"{source}: {key} must be a list")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PlantError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _name(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise PlantError(
            f"{where}: name must be a non-empty string, got {value!r} "
            "(quote names such as 'y' or 'on' that YAML reads as booleans)"
        )
    return value


def _state(entry: Any, k: int, source: str) -> State:
    where = f"{source}: states[{k}]"
    d = _mapping(entry, where, _STATE_KEYS, required={"name", "chi"})
    name = _name(d["name"], where)
    return State(name, _number(d["chi"], f"{where} ({name}): chi"), str(d.get("description", "")))


def _event(entry: Any, k: int, source: str) -> Event:
    where = f"{source}: events[{k}]"
    d = _mapping(entry, where, _EVENT_KEYS, required={"name", "controllable"})
    name = _name(d["name"], where)
    if not isinstance(d["controllable"], bool):
        raise PlantError(f"{where} ({name}): controllable must be true or false")
    return Event(name, d["controllable"], str(d.get("description", "")))


def _transition(entry: Any, k: int, source: str) -> tuple[str, str, str, float | None]:
    where = f"{source}: transitions[{k}]"
    d = _mapping(entry, where, _TRANSITION_KEYS, required={"from", "event", "to"})
    names = [_name(d[key], f"{where}: {key}") for key in ("from", "event", "to")]
    pi = None if d.get("pi") is None else _number(d["pi"], f"{where}: pi")
    return names[0], names[1], names[2], pi


def plant_fingerprint(plant: Plant) -> str:
    """A hash of the DFSA structure, χ and θ (not the nominal π̃): equal iff two plants are one model."""
    data = plant_to_mapping(plant)
    for transition in data["transitions"]:
        transition.pop("pi", None)
    data.pop("description")
    for entry in data["states"] + data["events"]:
        entry.pop("description")
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]
