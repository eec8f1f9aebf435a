"""Fuzzing of every parser (hypothesis): profiles, the per-example hang guard, the bench report.

Profiles (registered here, applied per test through :func:`fuzz_settings`, so loading this
folder never changes the settings of any other test):

* ``fuzz-ci`` (default): a few hundred examples per parser (fewer for the slow identification
  readers, see ``CI_EXAMPLES``), ``derandomize=True`` so a CI run is reproducible.
* ``fuzz-bench``: selected by ``FLIGHTCTL_FUZZ_EXAMPLES=N`` (scripts/bench_fuzz.py sets 10000):
  N examples per test, ``derandomize=False`` (a new sample every run). ``BENCH_CAPS`` caps the
  slowest parsers; ``FLIGHTCTL_FUZZ_EXAMPLES_<PARSER>=N`` overrides one parser's count.

Both use ``database=None`` (no example database: runs leave no state behind; hypothesis still
writes a patch under ``.hypothesis/`` when a test fails, which scripts/bench_fuzz.py sends to a
temporary folder) and a ``deadline``; on top of
that every example runs under :func:`guard`, a SIGALRM timer that raises :class:`FuzzHang`
inside an example that runs too long (hypothesis' deadline only judges an example once it has
returned, which a real hang never does). A slow or hung example is a failure, never a skip.

With ``FLIGHTCTL_FUZZ_REPORT=path`` the session writes a JSON report per test (parser, examples
run, failures classified as crash or hang, wall time) for scripts/bench_fuzz.py.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import time
from collections import defaultdict
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.errors import DeadlineExceeded

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"

ENV_EXAMPLES = "FLIGHTCTL_FUZZ_EXAMPLES"
ENV_REPORT = "FLIGHTCTL_FUZZ_REPORT"

# CI: examples per test, chosen so the whole folder runs in about a minute on 2 cores
CI_EXAMPLES = {
    "mavlink_link": 300,
    "mavlink_link_signed": 200,
    "sitl_codec": 300,
    "sitl_setpoints": 300,
    "sitl_server": 150,
    "sitl_thread": 25,
    "gains": 300,
    "design": 150,
    "vehicle": 300,
    "mission": 300,
    "faults": 300,
    "commands": 300,
    "commands_signed": 300,
    "ident_ulog": 80,
    "ident_record": 80,
    "identify_cli": 20,
}
# bench: at most this many examples for the command-line run of identify (~0.18 s each: a
# process per example; it wraps the same ULog and record readers, which run the full count at
# ~0.11 and ~0.08 s per example, against 3-20 ms for every other parser)
BENCH_CAPS: dict[str, int] = {"identify_cli": 1_000}

# deadline (ms) per example; the hang guard fires at GUARD_FACTOR times that. Typical examples
# take 3-20 ms (the identification readers 0.1-0.2 s): the margins are wide because CI shares a
# 2-core machine (a load of 4 made examples several times slower, and a deadline that trips on
# load is a flaky test, not a finding); a parser that is this slow on one input is a finding.
DEADLINE_MS = defaultdict(lambda: 10_000, {
    "sitl_server": 20_000,
    "sitl_thread": 30_000,
    "design": 20_000,
    "ident_ulog": 30_000,
    "ident_record": 30_000,
    "identify_cli": 60_000,
})
GUARD_FACTOR = 3.0

_COMMON = dict(
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much,
                           HealthCheck.large_base_example],
)
settings.register_profile("fuzz-ci", derandomize=True, **_COMMON)
settings.register_profile("fuzz-bench", derandomize=False, **_COMMON)


def bench_examples() -> int | None:
    """N when ``FLIGHTCTL_FUZZ_EXAMPLES=N`` selects the bench profile, else None (CI)."""
    text = os.environ.get(ENV_EXAMPLES, "").strip()
    if not text:
        return None
    n = int(text)
    if n < 1:
        raise ValueError(f"{ENV_EXAMPLES} must be a positive integer (got {text!r})")
    return n


PROFILE = "fuzz-bench" if bench_examples() is not None else "fuzz-ci"


def examples_for(parser: str) -> int:
    own = os.environ.get(f"{ENV_EXAMPLES}_{parser.upper()}", "").strip()
    if own:
        return int(own)
    n = bench_examples()
    if n is None:
        return CI_EXAMPLES[parser]
    return min(n, BENCH_CAPS.get(parser, n))


def fuzz_settings(parser: str) -> settings:
    """The active profile with this parser's example count and deadline."""
    return settings(settings.get_profile(PROFILE), max_examples=examples_for(parser),
                    deadline=DEADLINE_MS[parser])


# ------------------------------------------------------------------------------ hang guard


class FuzzHang(AssertionError):
    """An example ran past its time limit (a hang, or a parser far too slow on this input)."""


class guard:
    """``with guard(seconds, what):`` raises :class:`FuzzHang` in the example if it overruns.

    A SIGALRM interval timer (main thread only, which is where pytest runs tests); the previous
    handler and timer are restored on exit. Code under test that catches every exception (the
    ULog reader turns anything pyulog raises into a LogError) may swallow the FuzzHang raised in
    it: once the timer has fired, leaving the block raises FuzzHang again, whatever happened.
    """

    def __init__(self, seconds: float, what: str):
        self.seconds, self.what = float(seconds), what
        self.fired = False

    def _message(self) -> str:
        return f"{self.what}: example still running after {self.seconds:g} s"

    def _fire(self, signum, frame):
        self.fired = True
        raise FuzzHang(self._message())

    def __enter__(self):
        self.fired = False
        self._old = signal.signal(signal.SIGALRM, self._fire)
        signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, exc_type, exc, tb):
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, self._old)
        if self.fired and not isinstance(exc, FuzzHang):
            raise FuzzHang(self._message())
        return False


# ------------------------------------------------------------------------------ accounting

STATS: dict[str, dict] = defaultdict(lambda: {"examples": 0, "max_example_s": 0.0, "parser": ""})


def fuzz_target(parser: str):
    """Decorator for a property body: counts its examples and runs each under :class:`guard`.

    Apply it under ``@given`` (so hypothesis calls the counted, guarded function).
    """
    limit_s = DEADLINE_MS[parser] / 1000.0 * GUARD_FACTOR

    def wrap(fn):
        key = f"{fn.__module__}::{fn.__name__}"

        @functools.wraps(fn)
        def run(*args, **kwargs):
            entry = STATS[fn.__name__]
            entry["parser"] = parser
            entry["max_examples"] = examples_for(parser)
            entry["examples"] += 1
            t0 = time.perf_counter()
            try:
                with guard(limit_s, key):
                    return fn(*args, **kwargs)
            finally:
                entry["max_example_s"] = max(entry["max_example_s"], time.perf_counter() - t0)

        run.fuzz_parser = parser
        return run

    return wrap


def one_line_error(exc: BaseException, kind: type) -> str:
    """Assert ``exc`` is the documented error type with a one-line, non-empty message."""
    assert isinstance(exc, kind), f"{type(exc).__name__} escaped, not {kind.__name__}: {exc!r}"
    text = str(exc)
    assert text.strip(), f"{kind.__name__} with an empty message"
    assert len(text.splitlines()) == 1, f"{kind.__name__} message is not one line: {text!r}"
    return text


def finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


# ------------------------------------------------------------------------------ report

_RESULTS: dict[str, dict] = {}


def pytest_runtest_makereport(item, call):
    if call.when != "call" or os.environ.get(ENV_REPORT) is None:
        return
    fn = getattr(item, "function", None)
    parser = getattr(getattr(fn, "hypothesis", None), "inner_test", None)
    parser = getattr(parser, "fuzz_parser", None) or getattr(fn, "fuzz_parser", None)
    failures = []
    if call.excinfo is not None and not call.excinfo.errisinstance(pytest.skip.Exception):
        for exc in _leaves(call.excinfo.value):  # hypothesis reports each distinct bug
            kind = "hang" if isinstance(exc, (FuzzHang, DeadlineExceeded)) else "crash"
            text = f"{type(exc).__name__}: {exc}".splitlines()[0][:500]
            failures.append({"kind": kind, "error": text})
    outcome = "passed" if call.excinfo is None else "skipped" if not failures else "failed"
    _RESULTS[item.nodeid] = {"name": item.name, "parser": parser, "wall_s": round(call.duration, 3),
                             "outcome": outcome, "failures": failures}


def _leaves(exc: BaseException) -> list[BaseException]:
    if isinstance(exc, BaseExceptionGroup):
        return [leaf for sub in exc.exceptions for leaf in _leaves(sub)]
    return [exc]


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get(ENV_REPORT)
    if not path:
        return
    tests = []
    for nodeid, res in _RESULTS.items():
        stats = STATS.get(res["name"].split("[")[0], {})
        tests.append({"nodeid": nodeid, **res, "parser": res["parser"] or stats.get("parser"),
                      "examples": stats.get("examples", 0), "max_examples": stats.get("max_examples"),
                      "max_example_s": round(stats.get("max_example_s", 0.0), 3)})
    doc = {"profile": PROFILE, "examples_setting": bench_examples(), "exitstatus": int(exitstatus), "tests": tests}
    Path(path).write_text(json.dumps(doc, indent=2), encoding="utf-8")
