"""Project-wide promises: pure cores, and the README's test command is the one CI runs."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


CORE_PACKAGES = ("protocol", "estimator", "supervisor", "robot_sim")


def core_modules() -> list[str]:
    """Every module of the core packages (found on disk, so a new one cannot be left out), and agents.offline."""
    import pkgutil

    found = list(CORE_PACKAGES)
    for package in CORE_PACKAGES:
        found += [m.name for m in pkgutil.walk_packages([str(ROOT / package)], prefix=f"{package}.")]
    return [*found, "agents.offline"]


CORES = core_modules()


def test_cores_never_import_zenoh():
    code = f"import sys, {', '.join(CORES)}; print('zenoh' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "False"


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```\n(.*?)\n```", readme, flags=re.S)
    test_command = next(b for b in blocks if "pytest" in b)
    assert test_command in (ROOT / ".ci" / "run").read_text()
