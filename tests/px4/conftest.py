"""The real PX4 autopilot (SITL, SIH physics) as a test fixture.

Runs whenever PX4 is found (see :func:`flightctl.px4.sitl.locate`): ``FLIGHTCTL_PX4_SITL``
(a start script like ``../shared/px4-sih/start``, or a PX4 build dir from
``make px4_sitl sihsim_hex``), else ``<repo>/../shared/px4-sih/start``. Where PX4 is found,
a PX4 that does not start or misbehaves FAILS the tests; elsewhere they are skipped with a
one-line reason.

Environment: ``FLIGHTCTL_PX4_INSTANCE`` (default: the first free of 3-6; ports 14540+N, 18570+N), ``FLIGHTCTL_PX4_SPEED``
(PX4_SIM_SPEED_FACTOR, default 5). One PX4 at a time; each is stopped by its pid, always.
"""

from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightctl.px4.sitl import ENV_VAR, Px4Error, Px4Sitl, free_instance, locate

from ..conftest import csv_rows

REPO = Path(__file__).resolve().parents[2]
GAINS = REPO / "gains" / "px4_sih_hex.toml"
# instance N: ports 14540+N, 14580+N, 18570+N. Default: the first free one of 3-6, so that a test run
# never collides with someone else's PX4 (instance 0, or another test run on this machine)
INSTANCE = int(os.environ["FLIGHTCTL_PX4_INSTANCE"]) if os.environ.get("FLIGHTCTL_PX4_INSTANCE") else None
SPEED = float(os.environ.get("FLIGHTCTL_PX4_SPEED", "5"))
MAX_TILT_RAD = 0.6  # the gains file's u_max_rad: 5 m/s at 1.0 kg against SIH's drag needs ~0.5 rad


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    source, why = locate()
    for item in items:
        if Path(str(item.fspath)).is_relative_to(here):
            item.add_marker(pytest.mark.px4)
            if source is None and not os.environ.get(ENV_VAR):
                item.add_marker(pytest.mark.skip(reason=why))


@pytest.fixture(scope="session")
def px4_source():
    source, why = locate()
    if source is None:
        if os.environ.get(ENV_VAR):
            pytest.fail(why)  # asked for explicitly: a wrong path is an error, not a skip
        pytest.skip(why)
    return source


def pick_instance() -> int:
    if INSTANCE is not None:
        return INSTANCE
    n = free_instance((3, 4, 5, 6))
    if n is None:
        pytest.fail("PX4 instances 3-6 are all in use (ports 14540+N, 14580+N, 18570+N): other PX4s running?")
    return n


_RUNNING: list[Px4Sitl] = []


def _stop_all() -> None:
    for s in _RUNNING:
        s.stop()


def _on_sigterm(signum, frame) -> None:
    # pytest killed by a timeout: stop our PX4s first (teardown would not run), then die as asked
    _stop_all()
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def _guard() -> None:
    """PX4 runs detached (setsid): make sure it dies with this test process, however that ends."""
    if not getattr(_guard, "done", False):
        atexit.register(_stop_all)
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
            signal.signal(signal.SIGTERM, _on_sigterm)
        _guard.done = True


def _start(source, tmp: Path, **kw) -> Px4Sitl:
    kw.setdefault("instance", pick_instance())
    kw.setdefault("speed_factor", SPEED)
    _guard()
    sitl = Px4Sitl(source=source, run_dir=tmp, **kw)
    _RUNNING.append(sitl)
    try:
        sitl.start()
    except Px4Error as exc:
        pytest.fail(f"PX4 misbehaved: {exc}")
    return sitl


@pytest.fixture
def px4_factory(px4_source, tmp_path):
    """``start(**Px4Sitl kwargs)``: a fresh PX4 in its own run dir; every one is stopped at teardown."""
    started: list[Px4Sitl] = []

    def start(**kw) -> Px4Sitl:
        for s in started:  # never two at once on this machine
            s.stop()
        sitl = _start(px4_source, tmp_path / f"px4-{len(started)}", **kw)
        started.append(sitl)
        return sitl

    yield start
    for s in started:
        s.stop()
        assert not s.alive(), f"PX4 pid {s._pid} still running after stop"


@pytest.fixture
def px4(px4_factory):
    """A fresh PX4 SIH hexacopter (1.0 kg) at the test speed factor."""
    return px4_factory()


class Fly:
    """``python -m flightctl fly`` as a subprocess against a PX4."""

    def __init__(self, px4: Px4Sitl, record: Path, *args: str, gains: Path = GAINS, takeoff: float | None = 5.0):
        self.record = record
        cmd = [sys.executable, "-m", "flightctl", "fly", "--connect", px4.offboard_url, "--gains", str(gains),
               "--clock", "vehicle", "--out", str(record), "--no-live", "--max-tilt", f"{MAX_TILT_RAD:g}", *args]
        if takeoff is not None:
            cmd += ["--takeoff", f"{takeoff:g}"]
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.stdout = self.stderr = ""

    def wait(self, timeout_s: float = 120.0) -> int:
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.stdout, self.stderr = self.proc.communicate()
            raise AssertionError(f"flightctl fly did not finish in {timeout_s:g} s:\n{self.stderr[-3000:]}")
        return self.proc.returncode

    def rows(self) -> list[dict]:
        path = self.record / "flight.csv"
        if not path.exists():
            return []
        return csv_rows(path)

    def wait_mission_time(self, seconds: float, timeout_s: float) -> None:
        """Until the record shows ``seconds`` of vehicle time in the OFFBOARD mission."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            rows = [r for r in self.rows() if r["state"] == "mission" and r["mode"] == "OFFBOARD"]
            if rows and float(rows[-1]["t_s"]) - float(rows[0]["t_s"]) >= seconds:
                return
            if self.proc.poll() is not None:
                out, err = self.proc.communicate()
                raise AssertionError(f"flightctl exited early ({self.proc.returncode}):\n{err[-3000:]}")
            time.sleep(0.1)
        raise AssertionError(f"no {seconds:g} s of OFFBOARD mission within {timeout_s:g} s:\n"
                             f"{self.proc.stderr.read()[-2000:] if self.proc.poll() is not None else ''}")

    def signal(self, sig=signal.SIGTERM) -> None:
        self.proc.send_signal(sig)


@pytest.fixture
def fly():
    flights: list[Fly] = []

    def start(px4, record, *args, **kw) -> Fly:
        f = Fly(px4, record, *args, **kw)
        flights.append(f)
        return f

    yield start
    for f in flights:
        if f.proc.poll() is None:
            f.proc.kill()
            f.proc.communicate()
