"""What the viewer and fleet benches share: a quiet machine, a fresh mosquitto, a real-time flight
of ``flightctl fly --clock wall`` against the SITL at 1x, and the loop's lateness from its record.
(Not a bench itself: scripts/bench.py runs only ``bench_*.py``.)"""

from __future__ import annotations

import contextlib
import csv
import getpass
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
MAX_LOAD = float(os.environ.get("BENCH_MAX_LOAD", "0.7"))  # the 1-minute load a run may start at
QUIET_WAIT_S = float(os.environ.get("BENCH_QUIET_WAIT_S", "900"))


def load1() -> float:
    return os.getloadavg()[0]


def wait_quiet(say=lambda text: print(text, file=sys.stderr, flush=True)) -> float:
    """Wait (at most QUIET_WAIT_S) for the 1-minute load to fall below MAX_LOAD: another engineer's
    flights on the same 2 cores would be measured too. The load it started at (higher on timeout)."""
    t_end = time.monotonic() + QUIET_WAIT_S
    while load1() >= MAX_LOAD and time.monotonic() < t_end:
        say(f"bench: load {load1():.2f} >= {MAX_LOAD}: waiting for a quiet machine")
        time.sleep(15)
    return load1()


def free_port(kind=socket.SOCK_STREAM) -> int:
    from sitl.runner import free_ports

    return free_ports(1, kind)[0]


def at_idle_priority(cmd: list[str], idle: bool = True) -> list[str]:
    """``cmd`` run at SCHED_IDLE (util-linux ``chrt --idle 0``), for a process that stands for another
    computer: it takes only the CPU the flight leaves. (Not a ``preexec_fn``: the benches have threads
    when they start their children, and a ``preexec_fn`` can deadlock a child forked beside them.)"""
    return ["chrt", "--idle", "0", *cmd] if idle else list(cmd)


@contextlib.contextmanager
def on_cpus(cpus: set[int] | None):
    """Run the block with the calling thread on ``cpus`` (None: as it is): the processes and threads
    it starts inherit them (Linux affinity)."""
    if not cpus:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


@contextlib.contextmanager
def mosquitto(idle: bool = False):
    """A fresh broker (anonymous, loopback): (its URL, its pid); ``idle``: at SCHED_IDLE
    (:func:`at_idle_priority`; ``chrt`` execs mosquitto, so the pid is the broker's)."""
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        conf = Path(tmp) / "mosquitto.conf"
        conf.write_text(f"user {getpass.getuser()}\nlistener {port} 127.0.0.1\nallow_anonymous true\n"
                        "persistence false\nmax_queued_messages 10000\n")
        proc = subprocess.Popen(at_idle_priority(["mosquitto", "-c", str(conf)], idle),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                    break
                except OSError:
                    time.sleep(0.05)
            yield f"mqtt://127.0.0.1:{port}", proc.pid
        finally:
            proc.terminate()
            proc.wait(5)


def cpu_s(pid: int) -> float:
    """A process's user + system CPU time so far (s)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(values) -> dict:
    a = np.abs(np.asarray(values, dtype=float))
    if not a.size:
        return {}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}


def mission_lateness(record: Path, window_s: tuple[float, float] | None = None) -> dict:
    """The loop's tick lateness (ms) over the mission's ticks, its overruns and period jitter;
    ``window_s`` (monotonic, the record's ``wall_s`` clock: the same system-wide clock) also splits
    the lateness into the ticks inside and outside that window."""
    rows = list(csv.DictReader(open(record, newline="")))
    mission = [r for r in rows if r["state"] == "mission" and r["tick_period_s"]]
    lateness = [float(r["tick_lateness_s"]) * 1e3 for r in mission]
    jitter = [float(r["tick_period_s"]) * 1e3 - 20.0 for r in mission]
    out = {"tick_lateness_ms": pct(lateness), "period_jitter_ms": pct(jitter), "mission_ticks": len(mission),
           "overruns": int(mission[-1]["overruns"]) if mission else None}
    if window_s is not None:
        inside = [x for x, r in zip(lateness, mission) if window_s[0] <= float(r["wall_s"]) <= window_s[1]]
        outside = [x for x, r in zip(lateness, mission) if not window_s[0] <= float(r["wall_s"]) <= window_s[1]]
        out["tick_lateness_ms_inside_window"] = pct(inside)
        out["tick_lateness_ms_outside_window"] = pct(outside)
    return out


class WallFlight:
    """``flightctl fly --clock wall`` at 1x against a fresh SITL, for ``duration_s`` of mission;
    ``flight_cpus``: the flight's cores (the SITL keeps the caller's)."""

    def __init__(self, duration_s: float, *extra: str, flight_cpus: set[int] | None = None):
        from sitl.runner import SitlProcess

        self._tmp = tempfile.TemporaryDirectory()
        self.out = Path(self._tmp.name) / "run"
        self._sitl_cm = SitlProcess(speed="1", lockstep=False, gcs=False, lockstep_timeout_s=1.0)
        self.sitl = self._sitl_cm.__enter__()
        with on_cpus(flight_cpus):  # the child inherits this thread's cores
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "flightctl", "fly", "--connect", f"udpin:127.0.0.1:{self.sitl.client_port}",
                 "--gains", str(REPO / "gains" / "sitl_hexa960.toml"), "--clock", "wall", "--takeoff", "5",
                 "--velocity", "2,0", "--duration", f"{duration_s:g}", "--out", str(self.out), "--no-live", "--json",
                 *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
        self.duration_s = duration_s

    def wait_for_mission(self, timeout_s: float = 120.0) -> float:
        """Block until the record shows the mission (monotonic time then)."""
        t_end = time.monotonic() + timeout_s
        path = self.out / "flight.csv"
        while time.monotonic() < t_end:
            if path.exists() and ",mission," in path.read_text():
                return time.monotonic()
            if self.proc.poll() is not None:
                raise RuntimeError(f"fly exited early: {self.proc.stderr.read()[-1500:]}")
            time.sleep(0.1)
        raise RuntimeError("the flight never reached its mission")

    def finish(self, window_s: tuple[float, float] | None = None) -> dict:
        import json

        try:
            out, err = self.proc.communicate(timeout=self.duration_s * 3 + 120)
        finally:
            self._sitl_cm.__exit__(None, None, None)
        summary = json.loads(out) if out.strip() else {}
        result = {"exit_code": self.proc.returncode, **mission_lateness(self.out / "flight.csv", window_s),
                  "viewer": summary.get("viewer"), "mqtt": summary.get("mqtt")}
        if self.proc.returncode != 0:
            result["stderr"] = err[-1500:]
        self._tmp.cleanup()
        return result
