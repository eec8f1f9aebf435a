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

from flightctl.exits import ExitCode
from flightctl.mavlink.gcs import GroundStation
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

    start.started = started
    yield start
    for s in started:
        s.stop()
        assert not s.alive(), f"PX4 pid {s._pid} still running after stop"


@pytest.fixture
def px4(px4_factory):
    """A fresh PX4 SIH hexacopter (1.0 kg) at the test speed factor."""
    return px4_factory()


class Fly:
    """``python -m flightctl fly`` as a subprocess against a PX4; its stderr goes to a file beside the
    record (``<record>.stderr.txt``), so that a failed test can show it whenever it fails."""

    def __init__(self, px4: Px4Sitl, record: Path, *args: str, gains: Path = GAINS, takeoff: float | None = 5.0):
        self.record = record
        cmd = [sys.executable, "-m", "flightctl", "fly", "--connect", px4.offboard_url, "--gains", str(gains),
               "--clock", "vehicle", "--out", str(record), "--no-live", "--max-tilt", f"{MAX_TILT_RAD:g}", *args]
        if takeoff is not None:
            cmd += ["--takeoff", f"{takeoff:g}"]
        self.cmd = cmd
        self.stderr_path = record.with_name(record.name + ".stderr.txt")
        with open(self.stderr_path, "x") as err:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO,
                                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.stdout = ""

    @property
    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    @property
    def said(self) -> str:
        """stderr as one line: the console wraps long lines (at 80 columns when not a terminal)."""
        return " ".join(self.stderr.split())

    def wait(self, timeout_s: float = 120.0) -> int:
        try:
            self.stdout, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.stdout, _ = self.proc.communicate()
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
                self.wait()
                raise AssertionError(f"flightctl exited early ({self.proc.returncode}):\n{self.stderr[-3000:]}")
            time.sleep(0.1)
        raise AssertionError(f"no {seconds:g} s of OFFBOARD mission within {timeout_s:g} s:\n{self.stderr[-2000:]}")

    def signal(self, sig=signal.SIGTERM) -> None:
        self.proc.send_signal(sig)

    def px4_took_the_takeoff(self) -> bool:
        """flightctl ended without flying because PX4 itself (a failsafe) left the take-off flightctl
        commanded, and flightctl left the vehicle to it, as it must."""
        return px4_took_the_takeoff(self.proc.returncode, self.said)


# what flightctl says when the vehicle left its take-off (flightctl.runtime.engagement.TakeoffWatch) or
# changed mode before flightctl took over (flightctl.runtime.supervisor)
PX4_TOOK_OVER = ("left the take-off for", "disarmed during the take-off", "before flightctl took over")
TAKEOFF_RETRIES = 1  # fresh PX4s after one that took the take-off itself


def px4_took_the_takeoff(exit_code: int, said: str) -> bool:
    """A flightctl command (fly, tune) that exited ``exit_code`` having said ``said`` (its stderr or
    its JSON reason, as one line) ended without flying because the vehicle left its take-off."""
    return exit_code == ExitCode.NOT_FLOWN and any(s in said for s in PX4_TOOK_OVER)


def fly_to_offboard(px4_factory, fly, record: Path, *args: str, px4: dict | None = None, timeout_s: float = 90,
                    **fly_kw) -> tuple[Px4Sitl, GroundStation, Fly]:
    """A fresh PX4 (``px4_factory(**px4)``), a ground station on it and ``flightctl fly --takeoff``
    until PX4 reports OFFBOARD; a take-off PX4 took is flown again (:func:`fly_again`)."""
    for attempt in range(1, TAKEOFF_RETRIES + 2):
        vehicle = px4_factory(**(px4 or {}))
        gcs = GroundStation(vehicle.gcs_url, vehicle.system_id, quiet=True)
        flight = fly(vehicle, record, *args, **fly_kw)
        try:
            gcs.wait_until(lambda g: g.mode == "OFFBOARD" or flight.proc.poll() is not None, timeout_s, "OFFBOARD")
        except BaseException:
            gcs.close()
            raise
        if gcs.mode == "OFFBOARD":
            return vehicle, gcs, flight
        gcs.close()
        flight.wait(30)
        fly_again(flight, vehicle, attempt, f"modes {gcs.modes_seen}")
    raise AssertionError("unreachable")


def fly_to_the_end(start_px4, fly, record: Path, *args: str, timeout_s: float = 120,
                   **fly_kw) -> tuple[Px4Sitl, Fly, int]:
    """``flightctl fly --takeoff`` on ``start_px4()`` until it exits; a take-off PX4 took is flown
    again on the next ``start_px4()`` (:func:`fly_again`)."""
    for attempt in range(1, TAKEOFF_RETRIES + 2):
        vehicle = start_px4()
        flight = fly(vehicle, record, *args, **fly_kw)
        code = flight.wait(timeout_s)
        if not flight.px4_took_the_takeoff():
            return vehicle, flight, code
        fly_again(flight, vehicle, attempt, f"exit {code}")
    raise AssertionError("unreachable")


def fly_again(flight: Fly, vehicle: Px4Sitl, attempt: int, seen: str) -> None:
    """After a flight that ended before OFFBOARD: passes (to fly once more on a fresh PX4) only if
    PX4 itself took the take-off and flightctl left the vehicle to it, at most
    :data:`TAKEOFF_RETRIES` times; the attempt's record and stderr are kept as ``<record>-not-flown-N``.

    On a starved machine PX4 may end a take-off itself: its baro and compass time out and it lands
    blind ("Failsafe: blind land", seen on a fresh-clone CI). That is not the controller's doing;
    ``compare --px4`` flies such a flight again too.
    """
    assert flight.px4_took_the_takeoff() and "OFFBOARD" not in {r["mode"] for r in flight.rows()}, (
        f"flightctl exited ({flight.proc.returncode}) without flying ({seen}):\n{flight.stderr[-3000:]}\n"
        f"PX4:\n{vehicle.log_tail(30)}")
    reason = flight.said.rpartition("flight ended: ")[2]
    print(f"attempt {attempt}: PX4 took the take-off ({reason}; {seen})")
    if attempt > TAKEOFF_RETRIES:
        raise AssertionError(f"PX4 took the take-off on {attempt} fresh PX4s:\n{vehicle.log_tail(30)}")
    kept = flight.record.with_name(f"{flight.record.name}-not-flown-{attempt}")
    if flight.record.exists():
        flight.record = flight.record.rename(kept)
    flight.stderr_path = flight.stderr_path.rename(kept.with_name(kept.name + ".stderr.txt"))


@pytest.fixture
def fly():
    flights: list[Fly] = []

    def start(px4, record, *args, **kw) -> Fly:
        f = Fly(px4, record, *args, **kw)
        flights.append(f)
        return f

    start.flights = flights
    yield start
    for f in flights:
        if f.proc.poll() is None:
            f.proc.kill()
            f.proc.communicate()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed PX4 test shows the end of flightctl's stderr and of PX4's log (what PX4 said: a
    failsafe, a sensor timeout), whatever step failed."""
    outcome = yield
    report = outcome.get_result()
    if report.when != "call" or not report.failed:
        return
    funcargs = getattr(item, "funcargs", {})
    for i, f in enumerate(getattr(funcargs.get("fly"), "flights", [])):
        if f.stderr_path.exists():
            report.sections.append((f"flightctl fly {i + 1} stderr (tail)", f.stderr[-4000:]))
    for i, sitl in enumerate(getattr(funcargs.get("px4_factory"), "started", [])):
        report.sections.append((f"PX4 {i + 1} log (tail)", sitl.log_tail(40)))
