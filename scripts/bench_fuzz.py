#!/usr/bin/env python3
"""Fuzz benchmark: every parser's hypothesis properties (tests/fuzz) under the bench profile.

``run() -> dict`` (imported by scripts/bench.py, ``--only fuzz``); ``python scripts/bench_fuzz.py
[--examples N]`` prints the same JSON. It runs ``pytest tests/fuzz`` in a subprocess with
``FLIGHTCTL_FUZZ_EXAMPLES=N`` (default 10,000 examples per test, ``derandomize=False``: a fresh
sample each run; the parsers capped in tests/fuzz/conftest.py ``BENCH_CAPS`` run fewer) and
``FLIGHTCTL_FUZZ_REPORT`` (the per-test report conftest.py writes), then sums per parser:

* ``examples``: examples the properties ran (calls of the property body; a failing test's
  shrinking adds to it), ``max_examples``: the profile's count for that parser's tests;
* ``crashes``: distinct failures that are not hangs (an exception other than the documented
  one-line error, or a broken invariant), ``hangs``: examples past the deadline or the hang guard;
* ``wall_s``: time in the parser's tests, ``max_example_s``: the slowest single example;
* ``failures``: the first line of each failure.

``FLIGHTCTL_FUZZ_BENCH_TIMEOUT_S`` bounds the whole run (default 3 hours). ``python
scripts/bench_fuzz.py NODE_ID...`` reruns only those tests (for instance one parser after a fix).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_EXAMPLES = 10_000


def run(examples: int | None = None, tests: list[str] | None = None) -> dict:
    """``tests``: pytest node ids to run instead of all of tests/fuzz (a rerun of one parser)."""
    examples = int(examples or os.environ.get("FLIGHTCTL_FUZZ_EXAMPLES") or DEFAULT_EXAMPLES)
    timeout_s = float(os.environ.get("FLIGHTCTL_FUZZ_BENCH_TIMEOUT_S", 3 * 3600))
    with tempfile.TemporaryDirectory(prefix="bench-fuzz-") as tmp:
        report = Path(tmp) / "report.json"
        env = dict(os.environ, FLIGHTCTL_FUZZ_EXAMPLES=str(examples), FLIGHTCTL_FUZZ_REPORT=str(report),
                   HYPOTHESIS_STORAGE_DIRECTORY=str(Path(tmp) / "hypothesis"))  # failure patches: not in the repo
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "ignore::DeprecationWarning",
               "-W", "ignore::hypothesis.errors.HypothesisWarning", "--basetemp", str(Path(tmp) / "pytest"),
               *(tests or ["tests/fuzz"])]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s)
            exit_code, tail = proc.returncode, (proc.stdout + proc.stderr)[-4000:]
        except subprocess.TimeoutExpired as exc:
            exit_code, tail = None, f"timed out after {timeout_s:g} s: {str(exc.stdout or '')[-2000:]}"
        wall_s = time.perf_counter() - t0
        doc = json.loads(report.read_text(encoding="utf-8")) if report.exists() else {"tests": []}
    parsers: dict[str, dict] = {}
    for t in doc["tests"]:
        if not t.get("parser"):
            continue  # the plain tests beside the properties (checks that the checks can fail)
        p = parsers.setdefault(t["parser"], {"examples": 0, "max_examples": 0, "crashes": 0, "hangs": 0,
                                             "wall_s": 0.0, "max_example_s": 0.0, "tests": [], "failures": []})
        p["examples"] += t["examples"]
        p["max_examples"] += t.get("max_examples") or 0
        p["wall_s"] = round(p["wall_s"] + t["wall_s"], 3)
        p["max_example_s"] = max(p["max_example_s"], t["max_example_s"])
        p["tests"].append(t["name"])
        for f in t["failures"]:
            p["crashes" if f["kind"] == "crash" else "hangs"] += 1
            p["failures"].append(f"{t['name']}: {f['error']}")
    totals = {k: sum(p[k] for p in parsers.values()) for k in ("examples", "crashes", "hangs")}
    return {
        "profile": doc.get("profile", "fuzz-bench"),
        "examples_per_test": examples,
        "pytest_exit_code": exit_code,
        "wall_s": round(wall_s, 1),
        **totals,
        "parsers": parsers,
        "other_tests": {t["name"]: t["outcome"] for t in doc["tests"] if not t.get("parser")},
        **({"pytest_tail": tail} if exit_code != 0 else {}),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=None, help=f"examples per test (default {DEFAULT_EXAMPLES})")
    ap.add_argument("tests", nargs="*", help="pytest node ids (default: all of tests/fuzz)")
    args = ap.parse_args()
    result = run(args.examples, args.tests)
    print(json.dumps(result, indent=2))
    return 0 if result["pytest_exit_code"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
