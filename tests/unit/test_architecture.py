"""Project-wide promises: pure cores, and the README's test command is the one CI runs."""

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


CORE_PACKAGES = ("protocol", "estimator", "supervisor", "robot_sim")


def core_modules() -> list[str]:
    """Every module of the core packages (found on disk, so a new one cannot be left out), and
    agents.offline.reports."""
    import pkgutil

    found = list(CORE_PACKAGES)
    for package in CORE_PACKAGES:
        found += [m.name for m in pkgutil.walk_packages([str(ROOT / package)], prefix=f"{package}.")]
    return [*found, "agents.offline.reports"]


CORES = core_modules()


def test_cores_never_import_zenoh():
    code = f"import sys, {', '.join(CORES)}; print('zenoh' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "False"


def test_an_agent_starts_without_the_offline_commands_modules():
    """Every process of a fleet starts through `agents.cli`: the lightest agents load neither scipy nor
    rich nor the offline commands (most of a second of CPU at each start on a slow machine)."""
    heavy = ("scipy", "rich", "agents.offline.commands", "agents.offline.reports", "estimator")
    for module in ("agents.cli", "agents.processes.router", "agents.processes.eventgen"):
        code = f"import sys, {module}; print(sorted(m for m in {heavy!r} if m in sys.modules))"
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
        assert result.stdout.strip() == "[]", f"{module} loads {result.stdout.strip()}"


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```\n(.*?)\n```", readme, flags=re.S)
    test_command = next(b for b in blocks if "pytest" in b)
    assert test_command in (ROOT / ".ci" / "run").read_text()


@pytest.mark.timeout(600)  # a real build: pip sets up an isolated build environment (on a loaded machine, minutes)
def test_the_install_builds_without_a_c_compiler(tmp_path):
    """The compiled event parser is optional: with no usable compiler the build warns and succeeds,
    and lmid then parses events in pure Python (which gives identical results)."""
    import shutil

    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for name in tracked:  # the sources as a clone has them, without this checkout's build
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, tmp_path / name)
    env = {**os.environ, "CC": "/bin/false", "LDSHARED": "/bin/false"}
    wheel = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-v", "-w", "wheels", "."]
    build = subprocess.run(wheel, cwd=tmp_path, capture_output=True, text=True, env=env)
    assert build.returncode == 0, build.stderr[-2000:]
    assert 'building extension "protocol._event_columns" failed' in build.stdout + build.stderr
    built = list((tmp_path / "wheels").glob("lmid-*.whl"))
    assert len(built) == 1 and not [n for n in zipfile.ZipFile(built[0]).namelist() if n.endswith(".so")]


def test_without_the_extension_the_pure_parser_serves(monkeypatch, pioneer):
    import protocol.event_columns as ec
    from protocol import messages
    from tests.support.events import events_from

    monkeypatch.setattr(ec, "_compiled", None)  # as an install without a compiler leaves it
    assert not ec.compiled_available() and ec.parser_name() == "python"
    payload = messages.encode_many("event", events_from(pioneer, "r1", __import__("numpy").random.default_rng(0), 9))
    assert ec.EventDecoder(pioneer).decode([payload], "r1").columns.size == 9
