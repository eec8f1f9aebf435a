"""Shared fixtures: the repository root, the paper's gains file and its design, and flights of
``flightctl fly`` against the SITL over real UDP, in lockstep.

* ``sitl_factory(**kw)``: SITL subprocesses on free ports (``sitl.runner.SitlProcess``).
* ``fly(sitl, record_dir, *args)``: start ``flightctl fly --json`` as a subprocess against it.
* ``gcs_for(sitl)``: flightctl's ground station on the SITL's GCS link (watch and command).
* ``read_record(path)``: the flight record as a list of dicts with floats where possible.
(Test modules import the helpers with ``from tests.conftest import ...``.)
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
PAPER_GAINS = REPO / "gains" / "hexa960.toml"


def pytest_sessionstart(session):
    """Byte-compile the packages the tests start as subprocesses (``python -m flightctl``, ``-m sitl``).
    With PYTHONDONTWRITEBYTECODE set (as on this machine) no interpreter caches them, and each of the
    suite's hundreds of subprocesses compiled them again (a `mission run --sitl`: 0.8 s more CPU)."""
    import compileall

    for package in ("flightctl", "sitl"):
        compileall.compile_dir(REPO / package, quiet=1)


@pytest.fixture(scope="session")
def paper_gains():
    from flightctl.gains import load_gains

    return load_gains(PAPER_GAINS)


@pytest.fixture(scope="session")
def paper_design(paper_gains):
    from flightctl.design import design

    return design(paper_gains)


SITL_GAINS = REPO / "gains" / "sitl_hexa960.toml"


@pytest.fixture
def sitl_factory():
    from sitl.runner import SitlProcess

    with contextlib.ExitStack() as stack:
        def start(**kw):
            kw.setdefault("speed", "max")
            kw.setdefault("lockstep", True)
            # generous wall-clock patience: a loaded CI machine must not break lockstep
            kw.setdefault("lockstep_timeout_s", 3.0)
            return stack.enter_context(SitlProcess(**kw))
        yield start


class Flight:
    """A running ``flightctl fly`` subprocess."""

    def __init__(self, sitl, record: Path, *args: str, url: str | None = None, gains: Path = SITL_GAINS):
        self.record = record
        cmd = [sys.executable, "-m", "flightctl", "fly", "--connect", url or f"udpin:127.0.0.1:{sitl.client_port}",
               "--gains", str(gains), "--clock", "lockstep", "--out", str(record), "--no-live", "--json", *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def wait(self, timeout_s: float = 120.0):
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            raise AssertionError(f"flightctl fly did not finish in {timeout_s} s:\n{err[-3000:]}")
        self.stdout, self.stderr = out, err
        # --json: stdout is exactly one JSON document, whatever the terminal
        self.summary = json.loads(out) if out.strip() else None
        return self.proc.returncode

    def wait_for_state(self, state: str, timeout_s: float = 60.0) -> None:
        """Block until the flight record shows ``state`` (the record is flushed twice a second)."""
        t_end = time.monotonic() + timeout_s
        path = self.record / "flight.csv"
        while time.monotonic() < t_end:
            if path.exists() and f",{state}," in path.read_text():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"flightctl exited early: {self.proc.stderr.read()[-2000:]}")
            time.sleep(0.05)
        seen = path.read_text().splitlines()[-3:] if path.exists() else []
        self.proc.kill()
        out, err = self.proc.communicate()
        raise AssertionError(f"flight record never reached {state!r}; last rows {seen}; stderr {err[-1500:]}")


@pytest.fixture
def fly():
    flights = []

    def start(sitl, record, *args, **kw) -> Flight:
        f = Flight(sitl, record, *args, **kw)
        flights.append(f)
        return f

    yield start
    for f in flights:
        if f.proc.poll() is None:
            f.proc.kill()
            f.proc.communicate()


def gcs_for(sitl, **kw):
    """flightctl's ground station on the SITL's GCS link (real UDP): watch the mode, command it."""
    from flightctl.mavlink.gcs import GroundStation

    return GroundStation(f"udpin://127.0.0.1:{sitl.gcs_client_port}", sitl.system_id, **kw)


def csv_rows(path: Path) -> list[dict]:
    """A CSV's rows as they are now, parsed from one read of its bytes: a DictReader on a file
    that grows under it takes the header for a row when its first read finds the file empty."""
    return list(csv.DictReader(io.StringIO(Path(path).read_bytes().decode("utf-8"), newline="")))


def read_record(path: Path) -> list[dict]:
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = {}
            for k, v in r.items():
                try:
                    row[k] = float(v)
                except (TypeError, ValueError):
                    row[k] = v
            rows.append(row)
    return rows
