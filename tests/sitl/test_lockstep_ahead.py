"""Lockstep at full speed computes the next batch while the client answers: what it holds, and when
an answer acts (sitl/README.md, "Time, speed and lockstep")."""

from __future__ import annotations

import select
import socket
import time

import pytest

from sitl.mavlink import codec
from sitl.mavlink.link import BUNDLE_BYTES, UdpLink

PERIOD_MS = 20


def _drain(c, window_s: float) -> list[bytes]:
    """Every datagram that reaches the client within window_s of wall time (raw, unparsed)."""
    out = []
    end = time.monotonic() + window_s
    while (left := end - time.monotonic()) > 0:
        r, _, _ = select.select([c.sock], [], [], left)
        if r:
            out.append(c.sock.recvfrom(65535)[0])
    return out


def _frames(data: bytes) -> list:
    return codec.parse_datagram(codec.new_mavlink(), data)[0]


@pytest.mark.sitl
def test_the_next_batch_is_held_until_the_client_answers(lockstep_sitl):
    """After a batch's terminator nothing of the next batch reaches the client before it answers
    (the SITL has computed most of it by then: well within the 30 ms looked at), then the whole
    batch comes, every frame stamped inside it, before its own terminator."""
    sitl, c = lockstep_sitl
    c.run_for(0.2)
    for _ in range(10):
        c.streaming = False
        t = c.step()                                   # a terminator, not answered yet
        early = [m for d in _drain(c, 0.03) for m in _frames(d)]
        assert all(m.get_type() == "SYSTEM_TIME" and m.time_boot_ms == t for m in early), \
            [m.get_type() for m in early]             # at most the terminator said again
        c.streaming = True
        c._send_setpoint()
        seen = []
        deadline = time.monotonic() + 5.0
        while not (seen and seen[-1].get_type() == "SYSTEM_TIME" and seen[-1].time_boot_ms > t):
            assert time.monotonic() < deadline, "no next batch"
            seen += [m for m in c._recv(0.5) if not (m.get_type() == "SYSTEM_TIME" and m.time_boot_ms == t)]
        for m in seen:
            c._on(m)
        assert seen[-1].time_boot_ms == t + PERIOD_MS
        stamped = [m.time_boot_ms for m in seen[:-1] if hasattr(m, "time_boot_ms")]
        assert stamped and all(t < s <= t + PERIOD_MS for s in stamped), stamped


@pytest.mark.sitl
def test_a_terminator_said_again_is_the_same_frame(lockstep_sitl):
    """Unanswered for longer than LOCKSTEP_RESEND_S (50 ms wall), the SITL repeats the terminator:
    the very frame it sent (sequence number included), not one framed after the held batch."""
    sitl, c = lockstep_sitl
    c.run_for(0.2)
    c.streaming = False
    c.step()
    got = _drain(c, 0.14)
    assert len(got) >= 2 and len(set(got)) == 1, got
    (m,) = _frames(got[0])
    assert m.get_type() == "SYSTEM_TIME" and m.time_boot_ms == c.time_boot_ms
    c.streaming = True
    c._send_setpoint()
    assert c.step() == m.time_boot_ms + PERIOD_MS      # the held batch, then the next terminator


@pytest.mark.sitl
def test_an_answer_acts_at_the_end_of_the_next_batch(lockstep_sitl):
    """What a client sends in answer to batch t is handled at t + one period, just before the
    commander tick that ends the batch computed meanwhile: a TIMESYNC's reply says so (tc1), and it
    comes in that batch, before its terminator."""
    sitl, c = lockstep_sitl
    c.run_for(0.2)
    for _ in range(5):
        c.streaming = False
        t = c.step()                                   # batch t, not answered yet
        c.streaming = True
        c.queue(c.mav.timesync_encode(0, t * 1_000_000))
        c._send_setpoint()                             # the answer: the TIMESYNC, then the setpoint
        c.last.pop("TIMESYNC", None)
        assert c.step() == t + PERIOD_MS
        reply = c.last["TIMESYNC"]
        assert reply.ts1 == t * 1_000_000 and reply.tc1 == (t + PERIOD_MS) * 1_000_000


# ------------------------------------------------------------------------------ UdpLink.hold
@pytest.fixture
def link_and_peers():
    peers = []
    for _ in range(2):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        peers.append(s)
    link = UdpLink("t", "127.0.0.1", 0, peers[0].getsockname(), system_id=1)
    yield link, peers
    link.close()
    for s in peers:
        s.close()


def _received(sock) -> list[bytes]:
    out = []
    while select.select([sock], [], [], 0.2)[0]:
        out.append(sock.recv(65535))
    return out


def test_a_held_link_sends_nothing_until_released_then_all_in_order(link_and_peers):
    link, (a, b) = link_and_peers
    link.hold()
    assert link.holding
    link.send_now(b"1" * 100)
    link.send_now(b"2" * 100)
    link.send_to_now(b"reply", b.getsockname())
    link.send_now(b"3" * 100)
    link.send_now(b"4" * (BUNDLE_BYTES - 50))        # does not fit with "3": a datagram of its own
    link.send_now(b"now", past_hold=True)             # (a repeated terminator)
    assert _received(a) == [b"now"] and _received(b) == []
    link.release()
    assert not link.holding
    # consecutive datagrams to the same destinations share one, up to BUNDLE_BYTES
    assert _received(a) == [b"1" * 100 + b"2" * 100, b"3" * 100, b"4" * (BUNDLE_BYTES - 50)]
    assert _received(b) == [b"reply"]
    link.send_now(b"after")                           # released: at once again
    assert _received(a) == [b"after"]


def test_a_held_link_with_faults_keeps_every_datagram_apart(link_and_peers):
    """A link fault acts on a datagram: what it did to each must reach the client as it did it."""
    link, (a, _) = link_and_peers
    link.faults = object()                            # (only its presence matters to release)
    link.hold()
    link.send_now(b"x")
    link.send_now(b"x")
    link.release()
    assert _received(a) == [b"x", b"x"]
