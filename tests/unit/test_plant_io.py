"""Plant files: the shipped model, the round trip, and every validation error."""

import copy
import json
import warnings

import numpy as np
import pytest

from protocol import PlantError, PlantWarning, load_plant, plant_from_mapping, plant_to_mapping, shipped_plants

BASE = {
    "name": "tiny",
    "theta": 0.1,
    "initial": "a",
    "states": [{"name": "a", "chi": 0.5}, {"name": "b", "chi": -0.5, "description": "bad"}],
    "events": [{"name": "go", "controllable": True}, {"name": "back", "controllable": False}],
    "transitions": [
        {"from": "a", "event": "go", "to": "b", "pi": 0.9},
        {"from": "b", "event": "back", "to": "a", "pi": 0.9},
    ],
}


def with_change(path: list, value):
    data = copy.deepcopy(BASE)
    target = data
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return data


def test_pioneer_is_shipped_and_matches_the_paper(pioneer):
    assert "pioneer-2at" in shipped_plants()
    assert pioneer.n_states == 17 and pioneer.n_events == 22
    assert pioneer.state_names[-2:] == ("q17", "q16")
    assert [e.name for e in pioneer.events if e.controllable] == list("adghisv")
    chi = dict(zip(pioneer.state_names, pioneer.chi, strict=True))
    assert chi == pytest.approx(
        {
            **{s: 0.0 for s in pioneer.state_names},
            "q2": 0.1,
            "q7": 0.8,
            "q8": 0.4,
            "q10": -0.2,
            "q13": -1.0,
            "q14": 0.3,
            "q16": -0.1,
        }
    )
    assert pioneer.nominal_pi_tilde().sum(axis=1) == pytest.approx(np.full(17, 0.95), abs=2e-4)
    assert "reconstructed" in pioneer.description.lower()


def test_round_trip_through_the_file_format(pioneer, tmp_path):
    again = plant_from_mapping(plant_to_mapping(pioneer))
    assert again.state_names == pioneer.state_names and again.event_names == pioneer.event_names
    np.testing.assert_array_equal(again.delta, pioneer.delta)
    np.testing.assert_array_equal(again.pi_nominal, pioneer.pi_nominal)
    path = tmp_path / "p.json"
    path.write_text(json.dumps(plant_to_mapping(pioneer)))
    np.testing.assert_array_equal(load_plant(path).delta, pioneer.delta)


def test_pi_is_optional_and_then_unknown():
    data = copy.deepcopy(BASE)
    del data["transitions"][0]["pi"]
    plant = plant_from_mapping(data)
    assert not plant.has_nominal
    with pytest.raises(PlantError, match=r"no nominal pi for \(a, go\)"):
        plant.nominal_pi_tilde()


def test_theta_per_state():
    plant = plant_from_mapping(with_change(["theta"], {"a": 0.1, "b": 0.05}))
    assert plant.theta.tolist() == [0.1, 0.05]
    with pytest.raises(PlantError, match="missing states"):
        plant_from_mapping(with_change(["theta"], {"a": 0.1}))


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (["states", 1, "name"], "a", "state 'a' is declared twice"),
        (["events", 1, "name"], "go", "event 'go' is declared twice"),
        (["transitions", 0, "to"], "zz", r"transitions? 0 .*unknown state 'zz'"),
        (["transitions", 0, "event"], "fly", "unknown event 'fly'"),
        (["transitions", 1], {"from": "a", "event": "go", "to": "a", "pi": 0.0}, r"\(a, go\) is already defined"),
        (["states", 0, "chi"], 1.5, r"state 'a': chi must lie in \[-1, 1\]"),
        (["transitions", 0, "pi"], -0.1, "pi must be a finite number >= 0"),
        (["transitions", 0, "pi"], 0.95, "state 'a': its pi values sum to 0.95"),
        (["theta"], 0.0, r"theta .* must lie in \(0, 1\)"),
        (["initial"], "zz", "initial state 'zz'"),
        (["states", 0, "colour"], "red", r"states\[0\]: unknown keys \['colour'\]"),
        (["events", 0, "controllable"], "yes", "controllable must be true or false"),
        (["states", 0, "name"], True, "name must be a non-empty string"),
        (["transitions", 0, "pi"], "x", "expected a number"),
        (["extra"], 1, r"unknown keys \['extra'\]"),
    ],
)
def test_errors_name_the_offending_entry(path, value, message):
    with pytest.raises(PlantError, match=message):
        plant_from_mapping(with_change(path, value))


def test_missing_top_level_key():
    data = copy.deepcopy(BASE)
    del data["initial"]
    with pytest.raises(PlantError, match=r"missing keys \['initial'\]"):
        plant_from_mapping(data)


def test_rounding_in_row_sums_is_tolerated():
    plant_from_mapping(with_change(["transitions", 0, "pi"], 0.9004))


def test_unreachable_states_warn():
    data = copy.deepcopy(BASE)
    data["states"].append({"name": "island", "chi": 0.0})
    with pytest.warns(PlantWarning, match="unreachable from a: island"):
        plant_from_mapping(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plant_from_mapping(BASE)


def test_reachability_is_a_search_of_every_path_from_the_initial_state():
    """Random plants (sparse and dense, some with long chains, a thousand states) against a plain
    breadth-first search over their transitions, one state at a time."""
    rng = np.random.default_rng(5)
    for n, m, density in ((1, 1, 1.0), (5, 2, 0.3), (40, 3, 0.2), (1000, 2, 0.5), (300, 1, 0.99)):
        for _ in range(5):
            defined = rng.random((n, m)) < density
            data = {
                "name": "random", "theta": 0.1, "initial": "s0",
                "states": [{"name": f"s{i}", "chi": 0.0} for i in range(n)],
                "events": [{"name": f"e{j}", "controllable": bool(j % 2)} for j in range(m)],
                "transitions": [
                    {"from": f"s{i}", "event": f"e{j}", "to": f"s{int(rng.integers(n))}", "pi": 0.9 / defined[i].sum()}
                    for i, j in zip(*np.nonzero(defined), strict=True)
                ],
            }  # fmt: skip
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", PlantWarning)
                plant = plant_from_mapping(data)
            seen, queue = {plant.initial}, [plant.initial]
            for i in queue:
                for j in np.flatnonzero(plant.defined[i]):
                    if (k := int(plant.delta[i, j])) not in seen:
                        seen.add(k)
                        queue.append(k)
            assert np.flatnonzero(plant.reachable()).tolist() == sorted(seen)


def test_file_errors(tmp_path):
    with pytest.raises(PlantError, match=r"no plant file 'missing.yaml'.*shipped: pioneer-2at"):
        load_plant("missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("states: [unclosed")
    with pytest.raises(PlantError, match=r"bad\.yaml:1:\d+: not valid YAML"):
        load_plant(bad)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(PlantError, match="expected a mapping, got list"):
        load_plant(listing)


@pytest.mark.parametrize(
    "name, text, refusal",
    [
        ("twice.yaml", "name: a\nstates: []\nname: b\n", r"twice.yaml:3:1: not valid YAML: the key 'name' twice"),
        ("twice.json", '{"name": "a", "name": "b"}', r"twice.json: not valid JSON: the key 'name' twice"),
    ],
)
def test_a_key_written_twice_is_refused(tmp_path, name, text, refusal):
    """PyYAML alone keeps the last of two `name:` keys silently, and so does json."""
    from protocol.plant_io import read_structured_file

    (tmp_path / name).write_text(text)
    with pytest.raises(PlantError, match=refusal):
        read_structured_file(tmp_path / name)


def test_an_exponent_without_a_dot_is_a_number():
    """PyYAML's YAML 1.1 reads `1e-1` as a string; lmid's files read it as YAML 1.2 and JSON do."""
    from protocol.plant_io import load_yaml

    read = load_yaml("pi: 1e-1\nq: -2E3\nr: 1.5e-2\nn: 7\ns: 1e\n")
    assert read == {"pi": 0.1, "q": -2000.0, "r": 0.015, "n": 7, "s": "1e"}
