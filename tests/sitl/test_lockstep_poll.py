"""The lockstep SITL polls for its client's answer before it sleeps (``--lockstep-spin``)."""

from __future__ import annotations

import os
import socket
import time

import pytest

from sitl.cli import build_parser, options_from_args
from sitl.mavlink.link import wait_readable
from sitl.runner import LOCKSTEP_SPIN_S, SitlProcess, SitlThread, lockstep_spin_s

TWO_CORES = len(os.sched_getaffinity(0)) >= 2


class _Sock:
    """A bound UDP socket that select() takes (as the SITL's links are)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()


def test_a_polling_wait_sees_a_waiting_datagram_and_gives_up_after_its_time():
    a, b = _Sock(), _Sock()
    try:
        assert wait_readable([a], 0.0005, poll_s=0.0005) is False
        start = time.perf_counter()
        assert wait_readable([a], 0.002, poll_s=0.002) is False
        assert time.perf_counter() - start >= 0.002  # polled the whole time, then gave up
        start = time.perf_counter()
        assert wait_readable([a], 0.003, poll_s=0.001) is False  # the poll, then a sleep for the rest
        assert time.perf_counter() - start >= 0.003
        b.sock.sendto(b"x", a.sock.getsockname())
        assert wait_readable([a, b], 0.5, poll_s=0.5) is True  # at once: the datagram is there
    finally:
        a.sock.close()
        b.sock.close()


def test_only_a_full_speed_lockstep_process_with_a_core_to_spare_polls():
    assert lockstep_spin_s("max", False) == 0.0
    assert lockstep_spin_s("1", True) == 0.0
    assert lockstep_spin_s(1.0, True) == 0.0
    assert lockstep_spin_s("max", True) == (LOCKSTEP_SPIN_S if TWO_CORES else 0.0)
    free_run = SitlProcess(speed="max", lockstep=False)
    assert "--lockstep-spin" not in free_run.args()
    paced = SitlProcess(speed=1.0, lockstep=True)
    assert "--lockstep-spin" not in paced.args()


@pytest.mark.skipif(not TWO_CORES, reason="one core: the SITL must not poll")
def test_a_lockstep_process_polls_and_a_thread_never_does():
    args = SitlProcess(speed="max", lockstep=True).args()
    i = args.index("--lockstep-spin")
    assert float(args[i + 1]) == LOCKSTEP_SPIN_S
    assert options_from_args(build_parser().parse_args(args)).lockstep_spin_s == LOCKSTEP_SPIN_S
    with SitlThread(speed="max", lockstep=True, gcs=False) as sitl:  # (the client's GIL)
        assert sitl.server.opts.lockstep_spin_s == 0.0


def test_the_cli_default_sleeps_at_once():
    assert options_from_args(build_parser().parse_args([])).lockstep_spin_s == 0.0
