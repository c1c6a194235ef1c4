"""The typing gate's own logic (`.ci/mypy_ratchet.py`), on made-up mypy reports: mypy itself is not run here."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / ".ci" / "mypy_ratchet.py"
spec = importlib.util.spec_from_file_location("mypy_ratchet", SCRIPT)
assert spec is not None and spec.loader is not None
ratchet = sys.modules.setdefault("mypy_ratchet", importlib.util.module_from_spec(spec))
spec.loader.exec_module(ratchet)  # registered first: its dataclasses look their module up


def report(**errors: int) -> str:
    """A mypy report with `errors[package]` errors in that package, among notes and the summary line."""
    lines = []
    for package, n in errors.items():
        for k in range(n):
            lines.append(f"{package}/sub/m{k % 3}.py:{k + 1}: error: Missing type arguments  [type-arg]")
            lines.append(f"{package}/sub/m{k % 3}.py:{k + 1}: note: See https://mypy.readthedocs.io")
    lines.append(f"Found {sum(errors.values())} errors in 9 files (checked 97 source files)")
    return "\n".join(lines) + "\n"


BASELINE = ratchet.Baseline({"agents": 25, "protocol": 15, "robot_sim": 0}, "2.5.0")


def test_errors_are_counted_per_top_level_package_and_notes_are_not_errors():
    text = report(agents=26, protocol=3) + "estimator/a.py:7:12: error: Returning Any  [no-any-return]\n"
    assert ratchet.count_errors(text) == {"agents": 26, "protocol": 3, "estimator": 1}


def test_a_count_above_its_baseline_fails_with_one_line_naming_the_package():
    lines = ratchet.rises(ratchet.count_errors(report(agents=26, protocol=15)), BASELINE, "2.5.0")
    assert lines == [
        "mypy ratchet: agents has 26 mypy --strict errors, above its baseline of 25: "
        "fix the new ones (`mypy --strict agents`)"
    ]


@pytest.mark.parametrize("agents", [0, 24, 25])
def test_counts_equal_to_or_below_the_baseline_pass(agents):
    assert ratchet.rises(ratchet.count_errors(report(agents=agents, protocol=15)), BASELINE, "2.5.0") == []


def test_a_package_missing_from_the_baseline_starts_at_zero():
    lines = ratchet.rises({"supervisor": 1}, BASELINE, "2.5.0")
    assert len(lines) == 1 and "supervisor has 1 mypy --strict errors, above its baseline of 0" in lines[0]


def test_another_mypy_version_is_named_beside_a_rise():
    (line,) = ratchet.rises({"agents": 30}, BASELINE, "2.6.1")
    assert line.endswith("(the baseline was measured with mypy 2.5.0, this is 2.6.1)")


def test_update_lowers_the_counts_that_fell_and_keeps_every_package():
    new = ratchet.lowered({"agents": 20}, BASELINE, "2.5.0", ("agents", "protocol", "supervisor"))
    assert new.counts == {"agents": 20, "protocol": 0, "robot_sim": 0, "supervisor": 0}


def test_update_refuses_to_raise_the_baseline(tmp_path):
    path = tmp_path / "baseline.json"
    path.write_text(BASELINE.text())
    saved = tmp_path / "mypy.txt"
    saved.write_text(report(agents=20, protocol=16))
    with pytest.raises(ratchet.RatchetError, match="refusing to raise the baseline:\nmypy ratchet: protocol has 16"):
        ratchet.lowered(ratchet.count_errors(saved.read_text()), BASELINE, "2.5.0", ("agents", "protocol"))
    assert ratchet.main(["--output", str(saved), "--baseline", str(path), "--update"]) == 1
    assert ratchet.Baseline.load(path) == BASELINE  # nothing written, not even agents' fall


def test_the_command_line_fails_on_a_rise_passes_otherwise_and_update_writes_the_fall(tmp_path, capsys):
    path = tmp_path / "baseline.json"
    path.write_text(BASELINE.text())
    saved = tmp_path / "mypy.txt"
    saved.write_text(report(agents=26, protocol=15))
    assert ratchet.main(["--output", str(saved), "--baseline", str(path)]) == 1
    assert "agents has 26 mypy --strict errors, above its baseline of 25" in capsys.readouterr().err
    saved.write_text(report(agents=25, protocol=15))
    assert ratchet.main(["--output", str(saved), "--baseline", str(path)]) == 0
    saved.write_text(report(agents=3, protocol=15))
    assert ratchet.main(["--output", str(saved), "--baseline", str(path)]) == 0
    assert "fell: {'agents': '3 < 25'}" in capsys.readouterr().out
    assert ratchet.main(["--output", str(saved), "--baseline", str(path), "--update"]) == 0
    assert json.loads(path.read_text())["counts"] == {"agents": 3, "protocol": 15, "robot_sim": 0} | {
        p: 0 for p in ratchet.PACKAGES if p not in ("agents", "protocol")
    }


@pytest.mark.parametrize(
    "text", ['{"counts": {"agents": -1}, "mypy": "2.5.0"}', '{"counts": {}}', '{"counts": {}, "mypy": "2", "x": 1}']
)
def test_a_malformed_baseline_is_refused(tmp_path, text):
    path = tmp_path / "baseline.json"
    path.write_text(text)
    with pytest.raises(ratchet.RatchetError, match=r"baseline\.json"):
        ratchet.Baseline.load(path)


def test_the_committed_baseline_covers_every_checked_package():
    assert set(ratchet.Baseline.load(ratchet.BASELINE).counts) == set(ratchet.PACKAGES)
