"""The MAVLink link's I/O off the event loop: a serial port nobody reads (a pty pair), consumer
exceptions, a ground station on a ``udpin`` port, and the tlog through a disk writer."""

from __future__ import annotations

import asyncio
import os
import select
import socket
import traceback

import pytest

from flightctl.mavlink import codec
from flightctl.mavlink.link import MavlinkLink
from flightctl.disk import DiskWriter

TEXT = b"x" * 50  # a 62-byte STATUSTEXT frame: the pty's ~14 kB buffer fills in a few hundred


def _statustext(link):
    return link.mav.statustext_encode(6, TEXT)


def _read_available(fd: int, parser, out: list, idle_s: float = 0.3) -> None:
    """Read ``fd`` until it stays silent for ``idle_s``, parsing what arrives into ``out``."""
    while select.select([fd], [], [], idle_s)[0]:
        out.extend(m for m in parser.parse_buffer(os.read(fd, 65536)) or [] if m.get_type() != "BAD_DATA")


async def test_a_serial_port_that_does_not_drain_never_blocks_the_loop():
    """Nobody reads the pty's other end: its buffer fills, the writer thread blocks in write(), its
    queue fills, and further frames are dropped and counted (without a sequence number), while a
    counter task keeps running. Once read, the frames handed on arrive in order, none skipped."""
    master, slave = os.openpty()
    link = MavlinkLink(f"serial://{os.ttyname(slave)}:115200", lambda m, t: None, serial_tx_frames=64)
    await link.open()
    ticks = 0

    async def counter():
        nonlocal ticks
        while True:
            ticks += 1
            await asyncio.sleep(0)

    task = asyncio.create_task(counter())
    try:
        sent = 0
        for k in range(1500):  # ~93 kB: far more than the pty and the queue hold
            sent += link.send(_statustext(link))
            if k % 25 == 0:
                before = ticks
                await asyncio.sleep(0)
                await asyncio.sleep(0)
                assert ticks > before  # the loop is free between sends: the counter ran
        c = link.counters
        assert c.tx_dropped > 0 and c.tx_messages == sent and c.tx_messages + c.tx_dropped == 1500
        assert link.tx.seq == sent % 256  # dropped frames took no sequence number
        got: list = []
        _read_available(master, codec.new_mavlink(), got)  # the port drains: the thread writes the rest
        lost = link.counters.tx_errors  # a write timeout (a very slow test run) tears exactly one frame
        assert len(got) == sent - lost
        if lost == 0:
            assert [m.get_seq() for m in got] == [k % 256 for k in range(sent)]
    finally:
        task.cancel()
        link.close()
        os.close(master)
        os.close(slave)


async def test_serial_frames_reach_the_port_and_close_lets_the_last_ones_leave():
    master, slave = os.openpty()
    link = MavlinkLink(f"serial://{os.ttyname(slave)}:115200", lambda m, t: None)
    await link.open()
    try:
        for _ in range(20):
            assert link.send(codec.heartbeat())
        link.close()  # waits briefly for the writer: a hand-back command sent last still leaves
        got: list = []
        _read_available(master, codec.new_mavlink(), got)
        assert [m.get_seq() for m in got] == list(range(20)) and link.counters.tx_dropped == 0
        assert link.send(codec.heartbeat()) is False  # closed
    finally:
        os.close(master)
        os.close(slave)


async def test_a_failed_serial_write_is_counted_with_its_error():
    """The other end goes away (a USB cable pulled: here the pty's master closes): the writer
    thread's failed write is a tx_error with its reason in last_error, as in the event loop before."""
    master, slave = os.openpty()
    device = os.ttyname(slave)  # (asked once the master is closed, the pty answers EIO)
    link = MavlinkLink(f"serial://{device}:115200", lambda m, t: None)
    await link.open()
    try:
        os.close(master)
        for _ in range(5):
            link.send(codec.heartbeat())
        await _until(lambda: link.counters.tx_errors == 5, "every failed write was counted")
        assert link.counters.tx_messages == 5  # handed on (numbered), then lost: the receiver sees a gap
        # the write saw the device go, or the reader did first and the loop closed the port under it, or the
        # reader's report of the loss came after the failed writes (the newest error is the one kept)
        assert link.counters.last_error.startswith(("SerialException: write failed",
                                                    "ConnectionError: serial port closed: the device was lost",
                                                    f"{device}: ")), link.counters.last_error
    finally:
        link.close()
        os.close(slave)


def test_a_consumer_exception_is_counted_reported_and_the_next_frame_still_arrives():
    got, errors = [], []

    def on_message(msg, arrival_s):
        if msg.get_type() == "ATTITUDE":
            raise ZeroDivisionError("a bug in the telemetry reader")
        got.append(msg.get_type())

    def on_error(exc, msg):
        errors.append((exc, msg.get_type(), traceback.format_exc()))

    link = MavlinkLink("udpin://127.0.0.1:14999", on_message, on_error=on_error)
    mav = codec.new_mavlink(1, 1)
    link.feed(mav.attitude_encode(10, 0.1, 0, 0, 0, 0, 0).pack(mav) + mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    assert got == ["HEARTBEAT"]
    (exc, kind, text), = errors
    assert isinstance(exc, ZeroDivisionError) and kind == "ATTITUDE" and "a bug in the telemetry reader" in text
    assert link.counters.consumer_errors == 1 and link.counters.rx_bad == 0 and link.counters.rx_messages == 2

    def broken_on_error(exc, msg):
        raise RuntimeError("the error path is broken too")

    quiet = MavlinkLink("udpin://127.0.0.1:14999", on_message, on_error=broken_on_error)
    plain = MavlinkLink("udpin://127.0.0.1:14999", on_message)
    for link in (quiet, plain):  # neither kills the link
        got.clear()
        link.feed(mav.attitude_encode(10, 0.1, 0, 0, 0, 0, 0).pack(mav), datagram=True)
        link.feed(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav), datagram=True)
        assert got == ["HEARTBEAT"] and link.counters.consumer_errors == 1 and link.counters.rx_bad == 0


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def _until(condition, what: str) -> None:
    for _ in range(200):
        if condition():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"never: {what}")


@pytest.mark.parametrize("reply_to", ["any", "vehicle"])
async def test_a_ground_station_on_a_udpin_port_hears_us_with_reply_to_any(reply_to):
    """The vehicle (system 1) spoke first; then QGroundControl (system 255) speaks on the port.
    ``any``: our frames go to QGroundControl, as system 1 (learnt via follow_vehicle);
    ``vehicle``: they keep going to the vehicle (the vehicle link's behaviour)."""
    port = _free_udp_port()
    link = MavlinkLink(f"udpin://127.0.0.1:{port}", lambda m, t: None, reply_to=reply_to)
    await link.open()
    vehicle, qgc = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    try:
        for s in (vehicle, qgc):
            s.bind(("127.0.0.1", 0))
            s.settimeout(0.3)
        v_mav, q_mav = codec.new_mavlink(1, 1), codec.new_mavlink(255, 190)
        vehicle.sendto(v_mav.heartbeat_encode(2, 12, 0, 0, 4).pack(v_mav), ("127.0.0.1", port))
        await _until(lambda: link.counters.rx_messages == 1, "the vehicle's heartbeat arrived")
        link.follow_vehicle(1)
        qgc.sendto(q_mav.heartbeat_encode(6, 8, 0, 0, 4).pack(q_mav), ("127.0.0.1", port))
        await _until(lambda: link.counters.rx_messages == 2, "the ground station's heartbeat arrived")
        assert link.send(codec.heartbeat())
        hearer, silent = (qgc, vehicle) if reply_to == "any" else (vehicle, qgc)
        (msg,) = codec.new_mavlink().parse_buffer(hearer.recv(65535))
        assert msg.get_type() == "HEARTBEAT" and (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 191)
        with pytest.raises(socket.timeout):
            silent.recv(65535)
    finally:
        link.close()
        vehicle.close()
        qgc.close()


def test_reply_to_must_be_known():
    with pytest.raises(ValueError, match="reply_to"):
        MavlinkLink("udpin://127.0.0.1:14999", lambda m, t: None, reply_to="gcs")


def _tlog_frames(path) -> list:
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while (msg := log.recv_match()) is not None:
        out.append((msg.get_type(), msg.get_srcSystem()))
    return out


@pytest.mark.parametrize("shared", [False, True], ids=["own-writer", "run-writer"])
async def test_the_tlog_holds_every_frame_in_and_out(tmp_path, shared):
    """Frames in (fed as datagrams) and out (to a plain UDP socket) reach the tlog by close."""
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    writer = DiskWriter() if shared else None
    target = writer.open(tmp_path / "flight.tlog") if shared else tmp_path / "flight.tlog"
    link = MavlinkLink(f"udpout://127.0.0.1:{sink.getsockname()[1]}", lambda m, t: None, tlog=target)
    await link.open()
    try:
        mav = codec.new_mavlink(1, 1)
        for k in range(100):
            link.feed(mav.attitude_encode(k, 0.1, 0, 0, 0, 0, 0).pack(mav), datagram=True)
            link.flush_log()  # harmless at 50 Hz
        link.follow_vehicle(1)
        assert link.send(codec.heartbeat())
    finally:
        link.close()
        sink.close()
    if shared:
        assert writer.close()
    assert _tlog_frames(tmp_path / "flight.tlog") == [("ATTITUDE", 1)] * 100 + [("HEARTBEAT", 1)]
    with pytest.raises(FileExistsError):  # one flight per tlog
        MavlinkLink("udpin://127.0.0.1:14999", lambda m, t: None, tlog=tmp_path / "flight.tlog")
