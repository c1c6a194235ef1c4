"""The typing gate: `mypy --strict` errors per top-level package may fall, never rise.

A whole-tree "no errors" gate cannot be switched on while the tree has errors, and one count for the
whole tree lets a new error in one package hide behind a fix in another. So CI counts per package
(the first folder of each error's path) and compares with the committed baseline,
`.ci/mypy-baseline.json`: a package above its baseline fails the run, with one line that names it.
Counts, not error lines, are kept: code that moves or is reformatted, as parallel branches do when
they are merged, changes no count.

    python .ci/mypy_ratchet.py            run mypy on PACKAGES and check the counts (CI does this)
    python .ci/mypy_ratchet.py --update   the same, then write the counts that fell into the baseline;
                                          a count that rose is refused, never written
    python .ci/mypy_ratchet.py --output FILE [--update]
                                          read a saved report of the baseline's mypy instead of running it

A package missing from the baseline has a baseline of 0: a new package starts clean. The baseline
also records the mypy version it was measured with, since a new mypy finds other errors; a check run
with another version says so beside any package that went up. Moving to a mypy that finds more is a
reviewed hand edit of the baseline, never `--update`.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / ".ci" / "mypy-baseline.json"
PACKAGES = ("agents", "estimator", "protocol", "robot_sim", "supervisor")
ERROR = re.compile(r"^(?P<path>[^:\s]+\.pyi?):\d+(?::\d+)?: error: ")


class RatchetError(Exception):
    """The counts cannot be checked or written: a count went up, or the baseline is malformed."""


@dataclass(frozen=True)
class Baseline:
    """The committed counts per package, and the mypy version that measured them."""

    counts: dict[str, int]
    mypy: str

    @classmethod
    def load(cls, path: Path) -> Baseline:
        data = json.loads(path.read_text())
        counts, version = data.get("counts"), data.get("mypy")
        if set(data) != {"counts", "mypy"} or not isinstance(counts, dict) or not isinstance(version, str):
            raise RatchetError(f"{path}: expected the keys 'counts' (package: n) and 'mypy', got {sorted(data)}")
        if not all(isinstance(n, int) and n >= 0 for n in counts.values()):
            raise RatchetError(f"{path}: every count must be an integer ≥ 0, got {counts}")
        return cls(dict(counts), version)

    def text(self) -> str:
        return json.dumps({"counts": dict(sorted(self.counts.items())), "mypy": self.mypy}, indent=2) + "\n"


def count_errors(report: str) -> dict[str, int]:
    """Errors per top-level package in a mypy report (notes and the summary line are not errors)."""
    found = (ERROR.match(line) for line in report.splitlines())
    return dict(Counter(Path(m["path"]).parts[0] for m in found if m))


def rises(counts: dict[str, int], baseline: Baseline, mypy: str) -> list[str]:
    """One line per package whose count is above its baseline; none when every count is at or below it."""
    version = "" if mypy == baseline.mypy else f" (the baseline was measured with mypy {baseline.mypy}, this is {mypy})"
    return [
        f"mypy ratchet: {package} has {n} mypy --strict errors, above its baseline of {allowed}:"
        f" fix the new ones (`mypy --strict {package}`){version}"
        for package, n in sorted(counts.items())
        if n > (allowed := baseline.counts.get(package, 0))
    ]


def lowered(counts: dict[str, int], baseline: Baseline, mypy: str, packages: tuple[str, ...]) -> Baseline:
    """The baseline with every package of `packages` at its count now; `RatchetError` if one went up."""
    refused = rises(counts, baseline, mypy)
    if refused:
        raise RatchetError("refusing to raise the baseline:\n" + "\n".join(refused))
    return Baseline({p: counts.get(p, 0) for p in sorted({*packages, *baseline.counts})}, mypy)


def run_mypy(packages: tuple[str, ...]) -> tuple[str, str]:
    """mypy's report on `packages`, run from the repository's root, and mypy's version."""
    command = [sys.executable, "-m", "mypy"]
    version = subprocess.run([*command, "--version"], capture_output=True, text=True, check=True, cwd=ROOT)
    done = subprocess.run([*command, "--strict", *packages], capture_output=True, text=True, cwd=ROOT)
    if done.returncode not in (0, 1):  # 1: errors found; anything else: mypy itself failed
        raise RatchetError(f"mypy exited with code {done.returncode}: {(done.stderr or done.stdout).strip()[-500:]}")
    return done.stdout, version.stdout.split()[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python .ci/mypy_ratchet.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--update", action="store_true", help="write the counts that fell into the baseline")
    parser.add_argument("--output", type=Path, help="a saved `mypy --strict` report to read instead of running mypy")
    parser.add_argument("--baseline", type=Path, default=BASELINE, help="the counts to check against")
    args = parser.parse_args(argv)
    try:
        baseline = Baseline.load(args.baseline)
        if args.output is None:
            report, version = run_mypy(PACKAGES)
        else:
            report, version = args.output.read_text(), baseline.mypy  # taken to be the baseline's mypy
        counts = count_errors(report)
        if args.update:
            new = lowered(counts, baseline, version, PACKAGES)
            args.baseline.write_text(new.text())
            print(f"mypy ratchet: baseline written: {new.counts} (mypy {new.mypy})")
            return 0
    except RatchetError as exc:
        print(exc, file=sys.stderr)
        return 1
    refused = rises(counts, baseline, version)
    for line in refused:
        print(line, file=sys.stderr)
    fell = {p: f"{counts.get(p, 0)} < {n}" for p, n in baseline.counts.items() if counts.get(p, 0) < n}
    hint = f"; fell: {fell}, lower the baseline with `python .ci/mypy_ratchet.py --update`" if fell else ""
    print(f"mypy ratchet: {dict(sorted(counts.items()))} against {baseline.counts}{hint}")
    return 1 if refused else 0


if __name__ == "__main__":
    sys.exit(main())
