"""Project-wide promises: pure cores, and the README's test command is the one CI runs."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


CORES = (
    "protocol",
    "protocol.keys",
    "protocol.messages",
    "protocol.random_plant",
    "estimator",
    "estimator.service",
    "estimator.modes",
    "estimator.drift",
    "estimator.uncertainty",
    "estimator.checkpoint",
    "supervisor",
    "supervisor.service",
    "supervisor.confident",
    "robot_sim",
    "robot_sim.eventgen",
    "robot_sim.eventlog",
    "robot_sim.scenario",
    "agents.offline",
)


def test_cores_never_import_zenoh():
    code = f"import sys, {', '.join(CORES)}; print('zenoh' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "False"


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```\n(.*?)\n```", readme, flags=re.S)
    test_command = next(b for b in blocks if "pytest" in b)
    assert test_command in (ROOT / ".ci" / "run").read_text()
