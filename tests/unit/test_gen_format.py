"""libFAUDES interop: lmid → .gen → libFAUDES reads it (and writes it back) → lmid, identical; the
.gen reader on what libFAUDES writes; `lmid plant draw`; `lmid solve --spec`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from agents.cli import main
from protocol.errors import PlantError
from protocol.gen_format import gen_text, load_gen_plant, read_gen, sidecar, sidecar_path
from protocol.plant_io import plant_to_mapping
from protocol.random_plant import random_plant

ONCE = (  # a spec: `i` at most once
    '<Generator name="once"> <Alphabet> i +C+ </Alphabet> <States> before after </States>'
    "<TransRel> before i after </TransRel> <InitStates> before </InitStates>"
    "<MarkedStates> before after </MarkedStates> </Generator>"
)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_pioneer_round_trip_through_libfaudes(capsys, tmp_path, pioneer):
    import faudes  # a test dependency (slow to load: only here and in supervisor.spec)

    gen = tmp_path / "pioneer.gen"
    assert run(capsys, "plant", "export", "pioneer-2at", gen)[0] == 0
    system = faudes.System()
    system.Read(str(gen))
    assert (system.Size(), system.AlphabetSize(), system.TransRelSize()) == (17, 22, int(pioneer.defined.sum()))
    controllable = {e.name for e in pioneer.events if e.controllable}
    assert {e for e in pioneer.event_names if system.Controllable(e)} == controllable
    assert system.InitStatesSize() == 1 and system.MarkedStatesSize() == 17
    rewritten = tmp_path / "by-faudes.gen"
    system.Write(str(rewritten))  # libFAUDES's own writing of it, comments and layout its own
    code, out, _ = run(capsys, "plant", "import", rewritten, "--chi", sidecar_path(gen))
    assert code == 0 and yaml.safe_load(out) == plant_to_mapping(pioneer)


@pytest.mark.filterwarnings("ignore::protocol.errors.PlantWarning")  # random plants may have unreachable states
@pytest.mark.parametrize("seed", range(5))
def test_random_plants_round_trip(seed, tmp_path):
    plant = random_plant(40, np.random.default_rng(seed), n_events=6)
    gen = tmp_path / "p.gen"
    gen.write_text(gen_text(plant))
    sidecar_path(gen).write_text(yaml.safe_dump(sidecar(plant)))
    assert plant_to_mapping(load_gen_plant(gen)) == plant_to_mapping(plant)


def test_reader_takes_what_libfaudes_writes():
    text = """<Generator> "old style"
    % a comment
    <Alphabet> a +C+ b u +o+ "c" </Alphabet>
    <States> 1 2 <Consecutive> 4 6 </Consecutive> named#9 after </States>
    <TransRel> 1 a 2  2 b named  named u 4  4 c after </TransRel>
    <InitStates> 1 </InitStates>
    <MarkedStates> <Consecutive> 5 6 </Consecutive> </MarkedStates>
    </Generator>"""
    g = read_gen(text, "t.gen")
    assert g.name == "old style" and g.events == ("a", "b", "u", "c") and g.controllable == {"a"}
    assert g.states == ("1", "2", "4", "5", "6", "named", "after")  # after is #10, after named#9
    assert g.transitions == (("1", "a", "2"), ("2", "b", "named"), ("named", "u", "4"), ("4", "c", "after"))
    assert g.initial == ("1",) and g.marked == ("5", "6")
    empty = read_gen('<Generator name="SupCon(a,b)"> <Alphabet> a </Alphabet> <States/> <TransRel/> </Generator>', "e")
    assert empty.states == () and empty.transitions == () and empty.initial == ()


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("<Alphabet> a </Alphabet>", "must open with <Generator>"),
        ('<Generator name="x"> <Alphabet> a </Alphabet> <States> q </States> <TransRel> q b q </TransRel>'
         "</Generator>", "not in the alphabet"),
        ('<Generator name="x"> <Alphabet> a </Alphabet> <States> q </States> <TransRel> q a r </TransRel>'
         "</Generator>", "unknown state 'r'"),
        ('<Generator name="x"> <Timed> </Timed> </Generator>', "unsupported section"),
        ('<Generator name="x"> <States> q', "never closed"),
    ],
)  # fmt: skip
def test_reader_names_what_it_cannot_read(text, error):
    with pytest.raises(PlantError, match=error):
        read_gen(text, "bad.gen")


def test_import_validates_as_plant_files_do(capsys, tmp_path, pioneer):
    gen = tmp_path / "p.gen"
    gen.write_text(gen_text(pioneer).replace("<InitStates>\nq0", "<InitStates>\nq0\nq1"))
    values = sidecar(pioneer)
    sidecar_path(gen).write_text(yaml.safe_dump(values))
    code, _, err = run(capsys, "plant", "import", gen)
    assert code == 2 and "one initial state" in err and err.count("\n") == 1
    gen.write_text(gen_text(pioneer).replace("</TransRel>", "q0 s q2\n</TransRel>"))
    code, _, err = run(capsys, "plant", "import", gen)
    assert code == 2 and "deterministic" in err
    gen.write_text(gen_text(pioneer))
    del values["chi"]["q5"]
    sidecar_path(gen).write_text(yaml.safe_dump(values))
    code, _, err = run(capsys, "plant", "import", gen)
    assert code == 2 and "misses states ['q5']" in err
    other = tmp_path / "elsewhere.gen"
    other.write_text(gen_text(pioneer))
    code, _, err = run(capsys, "plant", "import", other)
    assert code == 2 and "pass --chi FILE" in err


def test_separate_chi_and_pi_files(capsys, tmp_path, pioneer):
    gen = tmp_path / "p.gen"
    gen.write_text(gen_text(pioneer))
    values = sidecar(pioneer)
    (tmp_path / "chi.yaml").write_text(yaml.safe_dump({k: v for k, v in values.items() if k != "pi"}))
    (tmp_path / "pi.json").write_text(json.dumps({"pi": values["pi"]}))
    code, out, _ = run(capsys, "plant", "import", gen, "--chi", tmp_path / "chi.yaml", "--pi", tmp_path / "pi.json")
    assert code == 0 and yaml.safe_load(out) == plant_to_mapping(pioneer)
    code, out, _ = run(capsys, "plant", "import", gen, "--chi", tmp_path / "chi.yaml")
    assert code == 0 and "pi" not in yaml.safe_load(out)["transitions"][0]


def test_a_chi_or_pi_file_that_is_not_there_is_named(capsys, tmp_path, pioneer):
    gen = tmp_path / "p.gen"
    gen.write_text(gen_text(pioneer))
    (tmp_path / "p.lmid.yaml").write_text(yaml.safe_dump(sidecar(pioneer)))  # a sidecar that --chi overrides
    code, _, err = run(capsys, "plant", "import", gen, "--chi", tmp_path / "nonexistent.yaml")
    assert code == 2 and f"--chi {tmp_path / 'nonexistent.yaml'}: no such file" in err
    code, _, err = run(capsys, "plant", "import", gen, "--pi", tmp_path / "none.json")
    assert code == 2 and f"--pi {tmp_path / 'none.json'}: no such file" in err


def test_export_refuses_names_libfaudes_cannot_hold(tmp_path, pioneer):
    mapping = plant_to_mapping(pioneer)
    mapping["states"][3]["name"] = "has space"
    for t in mapping["transitions"]:
        t["from"], t["to"] = (x if x != "q3" else "has space" for x in (t["from"], t["to"]))
    mapping["initial"] = "q0"
    from protocol.plant_io import plant_from_mapping

    with pytest.raises(PlantError, match="cannot be a libFAUDES symbol"):
        gen_text(plant_from_mapping(mapping))


def test_draw_colours_states_and_strikes_out_disabled_events(capsys, tmp_path):
    policy = tmp_path / "policy.json"
    policy.write_text(json.dumps({"policy": {"disabled": [["q2", "i"], ["q3", "i"]]}}))
    source = tmp_path / "pioneer.dot"
    code, out, _ = run(capsys, "plant", "draw", "pioneer-2at", "--policy", policy, source)
    text = source.read_text()
    assert code == 0 and "2 events disabled" in out
    assert text.count("<S>") == 2 and text.count(" color=red") == 2 and '"q16\\n' in text and "#ffffff" in text
    policy.write_text(json.dumps({"disabled": [["q1", "o"]]}))  # o: an uncontrollable event
    code, _, err = run(capsys, "plant", "draw", "pioneer-2at", "--policy", policy, source)
    assert code == 2 and "uncontrollable" in err


def test_draw_renders_svg_and_png_with_graphviz_or_names_what_is_missing(capsys, tmp_path):
    """With graphviz's dot (CI installs it) the pictures; without it, exit 2 and what to install."""
    import shutil

    svg, png = tmp_path / "pioneer.svg", tmp_path / "pioneer.png"
    if shutil.which("dot") is None:
        code, _, err = run(capsys, "plant", "draw", "pioneer-2at", svg)
        assert code == 2 and "apt install graphviz" in err and not svg.exists()
        return
    policy = tmp_path / "policy.json"
    policy.write_text(json.dumps({"disabled": [["q2", "i"], ["q3", "i"]]}))
    assert run(capsys, "plant", "draw", "pioneer-2at", "--policy", policy, svg)[0] == 0
    text = svg.read_text()
    assert text.count("line-through") == 2 and "q16" in text and "#ffffff" in text.lower()
    assert run(capsys, "plant", "draw", "pioneer-2at", "--color-by", "mu", png)[0] == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_solve_with_a_spec(capsys, tmp_path):
    spec = tmp_path / "once.gen"
    spec.write_text(ONCE)
    code, out, _ = run(capsys, "solve", "pioneer-2at", "--spec", spec, "--json")
    report = json.loads(out)
    assert code == 0 and report["spec"] == "once"
    assert {tuple(t) for t in report["supcon"]["disabled"]} == {(q, "after", "i") for q in ("q2", "q3", "q14", "q17")}
    assert report["supcon"]["mu_initial"] <= report["optimal"]["mu_initial"] <= report["unconstrained"]["mu_optimal"]
    bad = tmp_path / "bad.gen"
    bad.write_text(spec.read_text().replace("i +C+", "zz +C+").replace("before i after", "before zz after"))
    code, _, err = run(capsys, "solve", "pioneer-2at", "--spec", bad)
    assert code == 2 and "not events of plant" in err


def test_draw_takes_the_policy_of_solve_with_a_spec_on_the_products_states(capsys, tmp_path):
    spec = tmp_path / "once.gen"
    spec.write_text(ONCE)
    code, out, _ = run(capsys, "solve", "pioneer-2at", "--spec", spec, "--json")
    report = json.loads(out)
    report["optimal"]["disabled"] = [["q2", "before", "i"], ["q17", "before", "a"]]  # a product policy
    policy = tmp_path / "spec-policy.json"
    policy.write_text(json.dumps(report))
    drawn = tmp_path / "product.dot"
    code, out, err = run(capsys, "plant", "draw", "pioneer-2at", "--spec", spec, "--policy", policy, drawn)
    assert code == 0 and "33 states, 2 events disabled" in out, err
    text = drawn.read_text()
    assert '"q2|before\\n' in text and '"q16|after\\n' in text and "the 4 events the spec removes" in text
    assert text.count("<S>") == 2
    code, _, err = run(capsys, "plant", "draw", "pioneer-2at", "--policy", policy, drawn)
    assert code == 2 and "pass --spec SPEC.gen" in err  # a product's policy needs the product


def test_draw_labels_edges_with_pi_and_marks_controllable_events_boldly(capsys, tmp_path, pioneer):
    drawn = tmp_path / "pi.dot"
    assert run(capsys, "plant", "draw", "pioneer-2at", "--label", "pi", drawn)[0] == 0
    text = drawn.read_text()
    pi = pioneer.nominal_pi_tilde()
    assert f"<B>s</B> {pi[0, pioneer.event_index['s']]:.3g}" in text  # q0 --s--> q1, controllable
    assert f"X {pi[pioneer.state_index['q16'], pioneer.event_index['X']]:.3g}" in text
    assert any("<B>s</B>" in line and "arrowtail=tee" in line and "penwidth=2.2" in line for line in text.splitlines())
    assert "<B>" not in next(line for line in text.splitlines() if "style=dashed" in line)
