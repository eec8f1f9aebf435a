"""Start the SITL for tests and scripts: in a thread or a subprocess, on free ports.

``SitlProcess`` (a subprocess running ``python -m sitl``; what the UDP tests use, so MAVSDK's
and the SITL's threads do not share a GIL) and ``SitlThread`` (same process, quicker to start)
are context managers with the same attributes::

    with SitlProcess(speed="max", lockstep=True) as sitl:
        conn = f"udpin:127.0.0.1:{sitl.client_port}"     # pymavlink
        url = f"udpin://127.0.0.1:{sitl.client_port}"    # MAVSDK

``client_port`` is where the SITL sends its offboard link (the client binds it),
``sitl_port`` is the SITL's own offboard port, ``gcs_client_port`` the GCS-link destination.
Ports are picked free, below the kernel's ephemeral range (:func:`free_udp_ports`), so tests can run in
parallel.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import threading
import time

from .server import SitlOptions, SitlServer


# Ports handed out are picked below the kernel's ephemeral range: many are bound only later (a SITL's
# remote ports wait for their client), and a socket the kernel numbers itself (a bind to 0, a first
# sendto) anywhere on the machine could take one in between; from below that range it never does.
# Each process takes them in turn from a block of its own (by its pid: a pool's workers start SITLs at
# the same time), so a port comes round again only after the whole block.
PORT_SPAN = 12000
PORT_BLOCKS = 16
_cursor: dict[int, int] = {}  # pid -> the next port to try (a forked child has its own pid, so its own block)


def _ephemeral_low() -> int:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default (and IANA's dynamic range starts at 49152, above it)


def port_block(pid: int | None = None) -> tuple[int, int]:
    """The ports [lo, hi) this process hands out."""
    top = _ephemeral_low()
    bottom = max(1024, top - PORT_SPAN)
    size = (top - bottom) // PORT_BLOCKS
    lo = bottom + (os.getpid() if pid is None else pid) % PORT_BLOCKS * size
    return lo, lo + size


def free_ports(n: int, kind: int = socket.SOCK_DGRAM) -> list[int]:
    """n distinct ports on 127.0.0.1 free now for ``kind`` (UDP, or ``socket.SOCK_STREAM``), from
    this process's block below the ephemeral range (:func:`port_block`), in turn."""
    lo, hi = port_block()
    pid = os.getpid()
    port = _cursor.get(pid, lo + (time.monotonic_ns() // 1000) % (hi - lo))  # (a run starts anywhere in it)
    ports: list[int] = []
    for _ in range(hi - lo):
        if len(ports) == n:
            break
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
                ports.append(port)
            except OSError:
                pass
        port = lo if port + 1 >= hi else port + 1
    _cursor[pid] = port
    if len(ports) < n:
        raise OSError(f"no {n} free ports in [{lo}, {hi})")
    return ports


def free_udp_ports(n: int) -> list[int]:
    """n UDP ports (:func:`free_ports`)."""
    return free_ports(n)


def free_tcp_port() -> int:
    """A TCP port (:func:`free_ports`): a broker's, a viewer's."""
    return free_ports(1, socket.SOCK_STREAM)[0]


def _speed_arg(speed) -> str:
    if speed in ("max", None) or (isinstance(speed, float) and math.isinf(speed)):
        return "max"
    return str(float(speed))


# how long (wall s) a lockstep SITL run for a flightctl flight waits for an answer before it free-runs:
# flightctl answers every batch (a TIMESYNC when it sends no setpoint), so only a stall or the
# client's end waits it out; a loaded machine's stalls are far shorter, and after the flight (a
# watch of what the vehicle does alone, the next phase of a tune) no more is lost than this
FLIGHT_LOCKSTEP_TIMEOUT_S = 1.0

# how long (wall s) a lockstep SITL process at full speed polls for its client's answer before it
# sleeps: on a virtual machine a wake from sleep costs tens of microseconds, about what the answer
# takes (measured on the 2-core development VM: closed-loop flights 1.2-1.4x faster with both sides
# polling); only with a core for each side, never in a thread of the client's process (the GIL)
LOCKSTEP_SPIN_S = 0.001


def lockstep_spin_s(speed, lockstep: bool) -> float:
    """The poll before sleep for a lockstep SITL at ``speed`` (0 where it would take a core from the client)."""
    full_speed = _speed_arg(speed) == "max"
    return LOCKSTEP_SPIN_S if lockstep and full_speed and len(os.sched_getaffinity(0)) >= 2 else 0.0


class _Base:
    can_poll = True  # may poll for the client's answer (lockstep_spin_s)

    def __init__(self, speed="max", lockstep: bool = False, gcs: bool = True,
                 extra_args: list[str] | None = None, instance: int = 0, seed: int = 0,
                 lockstep_timeout_s: float = 0.2, start_timeout_s: float = 10.0):
        self.client_port, self.sitl_port, self.gcs_port, self.gcs_client_port = free_udp_ports(4)
        self.speed = speed
        self.lockstep = lockstep
        self.gcs = gcs
        self.instance = instance
        self.seed = seed
        self.system_id = instance + 1
        self.lockstep_timeout_s = lockstep_timeout_s
        self.lockstep_spin_s = lockstep_spin_s(speed, lockstep) if self.can_poll else 0.0
        self.extra_args = list(extra_args or [])
        self.start_timeout_s = start_timeout_s

    def args(self) -> list[str]:
        a = ["--speed", _speed_arg(self.speed), "--instance", str(self.instance),
             "--seed", str(self.seed), "--bind", "127.0.0.1",
             "--offboard-port", str(self.sitl_port),
             "--offboard-remote-port", str(self.client_port),
             "--lockstep-timeout", str(self.lockstep_timeout_s)]
        if self.lockstep:
            a.append("--lockstep")
            if self.lockstep_spin_s > 0.0:
                a += ["--lockstep-spin", str(self.lockstep_spin_s)]
        if self.gcs:
            a += ["--gcs-port", str(self.gcs_port), "--gcs-remote-port", str(self.gcs_client_port)]
        else:
            a.append("--no-gcs")
        return a + self.extra_args

    @property
    def pymavlink_url(self) -> str:
        return f"udpin:127.0.0.1:{self.client_port}"

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.client_port}"


class SitlProcess(_Base):
    """``python -m sitl ...`` as a child process; stopped with SIGTERM (then SIGKILL)."""

    def __enter__(self) -> "SitlProcess":
        env = dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "sitl", *self.args()],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env)
        deadline = time.monotonic() + self.start_timeout_s
        line = ""
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line or line.startswith("SITL ready"):
                break
        if not line.startswith("SITL ready"):
            self.__exit__(None, None, None)
            raise RuntimeError(f"SITL did not start: {line!r} {self.stderr_text}")
        # keep draining stdout so the child never blocks on a full pipe
        self._drain = threading.Thread(target=self._drain_stdout, daemon=True)
        self._drain.start()
        return self

    def _drain_stdout(self) -> None:
        self.output_lines = []
        for line in self.proc.stdout:
            self.output_lines.append(line)

    stderr_text = ""

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        try:
            self.stderr_text = self.proc.stderr.read() if self.proc.stderr else ""
        except ValueError:
            pass
        for f in (self.proc.stdout, self.proc.stderr):
            if f:
                f.close()


class SitlThread(_Base):
    """The server in a daemon thread of this process; ``.server`` gives direct access."""

    can_poll = False  # a thread that polls holds the GIL its client needs

    def __enter__(self) -> "SitlThread":
        from .cli import build_parser, options_from_args
        opts: SitlOptions = options_from_args(build_parser().parse_args(self.args() + ["--quiet"]))
        opts.announce = False
        self.server = SitlServer(opts)
        self.thread = threading.Thread(target=self.server.run, name="sitl", daemon=True)
        self.thread.start()
        if not self.server.ready_event.wait(self.start_timeout_s):
            self.__exit__(None, None, None)
            raise RuntimeError("SITL thread did not start")
        return self

    def __exit__(self, *exc) -> None:
        self.server.stop()
        self.thread.join(timeout=5)
