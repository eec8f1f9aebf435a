"""The SITL's MAVLink input under hostile bytes: its codec, its setpoint decoders, the server.

* ``sitl.mavlink.codec.parse_datagram`` (unsigned and with signing): never raises, counts every
  non-empty datagram somewhere, leaves the parser reset so the next good datagram parses.
* ``decode_attitude_target`` / ``decode_position_target``: hostile field values and masks give a
  finite setpoint or a one-line ``SetpointError`` whose counter is one of the server's drop
  counters; nothing else.
* The server: an in-process ``SitlServer`` driven by hand (its own UDP sockets on loopback, its
  real ``UdpLink.poll`` -> ``_service`` -> ``_handle`` path, no thread, no sleeping) gets batches
  of hostile datagrams; no handler raises (``rx_handler_error`` stays 0), every datagram is
  counted, the simulated vehicle stays finite, and it still answers PARAM_REQUEST_READ.
* A live ``SitlThread`` gets the same over UDP and must still answer PARAM_REQUEST_READ and a
  HEARTBEAT request, with its drop counters counting the garbage.
"""

from __future__ import annotations

import math
import select
import socket
import time

import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from sitl.mavlink import codec
from sitl.mavlink.link import wait_readable
from sitl.runner import SitlThread, free_udp_ports
from sitl.server import DROP_COUNTERS, SitlOptions, SitlServer
from sitl.mavlink.signing import SigningConfig

from .conftest import finite, fuzz_settings, fuzz_target, one_line_error
from .mavlink_frames import COMMAND_TYPES, message, mutated, pack, raw_frame, raw_payload_frame

MAV = codec.MAV
KEY = bytes(range(7, 39))
LINK_COUNTERS = ("rx_messages", "rx_bad_crc", "rx_garbage", "rx_unsigned", "rx_bad_signature", "rx_oversize")
KNOWN_COMMANDS = [400, 176, 22, 21, 20, 511, 512, 520, 410, 519, 0, 65535]
REPLY_WAIT_S = 5.0  # an answer that takes longer than this (wall) is a failure
COMMAND_ATTEMPTS = 3  # a COMMAND_LONG sent again when unacknowledged (MAVLink command protocol)
MARKER_COMPONENT = 191  # our own request's sender; the hostile frames come from component 190


@st.composite
def command_frame(draw, mav):
    """A command or setpoint the SITL acts on, mostly addressed to it, hostile values."""
    msg = draw(message(COMMAND_TYPES))
    if hasattr(msg, "target_system") and draw(st.integers(0, 9)) > 0:
        msg.target_system = draw(st.sampled_from([1, 1, 1, 0]))
        if hasattr(msg, "target_component"):
            msg.target_component = draw(st.sampled_from([1, 1, 0]))
    if hasattr(msg, "command") and draw(st.booleans()):
        msg.command = draw(st.sampled_from(KNOWN_COMMANDS))
    if msg.get_type() in ("PARAM_SET", "PARAM_REQUEST_READ") and draw(st.booleans()):
        msg.param_id = draw(st.sampled_from([b"COM_OF_LOSS_T", b"MIS_TAKEOFF_ALT", b"SIM_MASS_KG", b"SIM_PAYLOAD",
                                             b"MPC_XY_VEL_MAX", b"NOPE", b""]))
    mav.seq = draw(st.integers(0, 255))
    return pack(mav, msg)


@st.composite
def hostile_datagram(draw, mav):
    kind = draw(st.sampled_from(["command", "command", "mutated", "payload", "random", "several", "oversize"]))
    if kind == "random":
        return draw(st.binary(max_size=draw(st.sampled_from([64, 600]))))
    if kind == "oversize":  # above the SITL's 2048-byte datagram limit
        return draw(st.binary(min_size=codec.MAX_DATAGRAM_BYTES + 1, max_size=codec.MAX_DATAGRAM_BYTES + 200))
    if kind == "payload":
        return draw(raw_payload_frame(system=255, component=190))
    if kind == "several":
        return b"".join(draw(st.lists(command_frame(mav), min_size=2, max_size=4)))
    data = draw(command_frame(mav))
    return draw(mutated(data)) if kind == "mutated" else data


def _total(counts) -> int:
    return sum(counts[k] for k in LINK_COUNTERS)


# ------------------------------------------------------------------------------ codec


def _codec_mav(signed: bool):
    if signed:
        return codec.new_mavlink(1, 1, SigningConfig(KEY))
    return codec.new_mavlink(1, 1)


@fuzz_settings("sitl_codec")
@given(signed=st.booleans(), data=st.data())
@fuzz_target("sitl_codec")
def test_parse_datagram_never_raises_and_counts_everything(signed, data):
    rx = _codec_mav(signed)
    peer = codec.new_mavlink(255, 190, SigningConfig(KEY) if signed else None)
    dgrams = data.draw(st.lists(hostile_datagram(peer), min_size=1, max_size=5))
    for dgram in dgrams:
        msgs, bad_crc, other = codec.parse_datagram(rx, dgram)
        assert isinstance(msgs, list) and bad_crc >= 0 and other >= 0
        assert all(m.get_type() != "BAD_DATA" for m in msgs)
        if dgram:
            assert len(msgs) + bad_crc + other >= 1, f"a {len(dgram)}-byte datagram vanished without a count"
        assert len(msgs) + bad_crc + other <= len(dgram) + 1
        assert len(rx.buf) - rx.buf_index == 0, "the parser kept bytes across datagrams"
        # the next good datagram parses, whatever came before
        probe = codec.pack(peer, peer.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        got, bad_crc, other = codec.parse_datagram(rx, probe)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and bad_crc == other == 0


@st.composite
def setpoint_message(draw):
    """SET_ATTITUDE_TARGET or SET_POSITION_TARGET_LOCAL_NED as the server gets it: built with
    hostile values, or decoded from a correct-CRC frame around random payload bytes."""
    cls = draw(st.sampled_from([MAV.MAVLink_set_attitude_target_message,
                                MAV.MAVLink_set_position_target_local_ned_message]))
    if draw(st.booleans()):
        msg = draw(message([cls]))
        if draw(st.booleans()):  # the masks and frames the decoders branch on
            msg.type_mask = draw(st.integers(0, 2**16 - 1) if cls.id == 84 else st.integers(0, 255))
        if hasattr(msg, "coordinate_frame") and draw(st.booleans()):
            msg.coordinate_frame = draw(st.sampled_from([MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_NED]))
        return msg
    payload = draw(st.binary(min_size=0, max_size=cls.unpacker.size + 4))
    rx = codec.new_mavlink(1, 1)
    msgs, _, _ = codec.parse_datagram(rx, raw_frame(cls.id, payload))
    assert len(msgs) == 1, "a correct-CRC frame of a known type must decode"
    return msgs[0]


@fuzz_settings("sitl_setpoints")
@given(msg=setpoint_message(), prev_q=st.sampled_from([(1.0, 0.0, 0.0, 0.0), (0.7071, 0.7071, 0.0, 0.0)]),
       prev_thrust=st.floats(0.0, 1.0), yaw=st.floats(-10.0, 10.0))
@fuzz_target("sitl_setpoints")
def test_setpoint_decoders_give_finite_setpoints_or_setpoint_error(msg, prev_q, prev_thrust, yaw):
    try:
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            kind, q, thrust, rates = codec.decode_attitude_target(msg, prev_q, prev_thrust)
            assert kind == "attitude" and finite(*q, thrust) and 0.0 <= thrust <= 1.0
            assert abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-3 or q == prev_q
            assert rates is None or finite(*rates)
        else:
            sp = codec.decode_position_target(msg, yaw)
            if sp[0] == "velocity":
                _, vel, yaw_sp = sp
            else:
                assert sp[0] == "position"
                _, pos, vel, yaw_sp = sp
                assert len(pos) == 3 and not all(math.isnan(p) for p in pos)
                assert all(math.isnan(p) or finite(p) for p in pos)
            assert finite(*vel) and (yaw_sp is None or finite(yaw_sp))
    except codec.SetpointError as exc:
        one_line_error(exc, codec.SetpointError)
        assert exc.counter in DROP_COUNTERS, exc.counter


# ------------------------------------------------------------------------------ server, by hand


class Peer:
    """A ground-station socket on the SITL's offboard remote port, with its own parser."""

    def __init__(self, port: int, dest: tuple):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.dest = dest
        self.mav = codec.new_mavlink(255, 190)
        self.marker = codec.new_mavlink(255, MARKER_COMPONENT)
        self.rx = codec.new_mavlink(255, 190)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def drain(self) -> list:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            out += codec.parse_datagram(self.rx, data)[0]

    def param_request(self, name: bytes) -> bytes:
        return codec.pack(self.mav, self.mav.param_request_read_encode(1, 1, name, -1))

    def heartbeat_request(self) -> bytes:
        """REQUEST_MESSAGE(HEARTBEAT) from MARKER_COMPONENT: its COMMAND_ACK (addressed to that
        component) is told apart from the acknowledgements of hostile frames' commands."""
        return codec.pack(self.marker, self.marker.command_long_encode(1, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0,
                                                                       MAV.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))

    def wait_for(self, wanted, service=None, timeout_s: float = REPLY_WAIT_S):
        """The first received message for which ``wanted(msg)``; pumps ``service`` while waiting.

        Bounded by ``timeout_s`` of wall time (an event wait, not a sleep)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if service is not None:
                service()
            for m in self.drain():
                if wanted(m):
                    return m
            select.select([self.sock], [], [], 0.05 if service is not None else 0.2)
        return None

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def server():
    ports = free_udp_ports(2)
    srv = SitlServer(SitlOptions(speed=math.inf, bind_host="127.0.0.1", offboard_local_port=ports[0],
                                 offboard_remote_port=ports[1], gcs_remote_port=None, quiet=True))
    peer = Peer(ports[1], ("127.0.0.1", ports[0]))
    yield srv, peer
    peer.close()
    srv.close()


def _service_until(srv: SitlServer, datagrams: int, before: int) -> None:
    """Run the server's input path until it has read ``datagrams`` more datagrams."""
    deadline = time.monotonic() + REPLY_WAIT_S
    while srv.drop_counters()["rx_datagrams"] < before + datagrams:
        assert time.monotonic() < deadline, "the SITL did not read every datagram sent to it"
        wait_readable(srv.links, 0.05)
        srv._service()


def _is_param(name: str):
    return lambda m: m.get_type() == "PARAM_VALUE" and codec_text(m.param_id) == name


def codec_text(value) -> str:
    if isinstance(value, bytes):
        value = value.decode(errors="replace")
    return value.split("\x00", 1)[0]


@fuzz_settings("sitl_server")
@given(data=st.data())
@fuzz_target("sitl_server")
def test_server_survives_hostile_datagrams_and_still_answers(server, data):
    srv, peer = server
    batch = data.draw(st.lists(hostile_datagram(peer.mav), min_size=1, max_size=6))
    before = srv.drop_counters()
    for dgram in batch:
        peer.send(dgram)
    _service_until(srv, len(batch), before["rx_datagrams"])
    srv._advance(0.02)  # let accepted setpoints and commands act on the simulated vehicle
    after = srv.drop_counters()
    assert after["rx_handler_error"] == before["rx_handler_error"], f"a handler raised: {srv.last_handler_error}"
    nonempty = sum(1 for d in batch if d)
    assert _total(after) - _total(before) >= nonempty, "a datagram was neither parsed nor counted as a drop"
    s = srv.v.state
    assert all(math.isfinite(x) for x in (*s.pos_ned_m, *s.vel_ned_mps, *s.q)), s
    assert s.pos_ned_m[2] <= 1e-6, "below the ground"
    # still answers
    peer.drain()
    peer.send(peer.param_request(b"MIS_TAKEOFF_ALT"))
    reply = peer.wait_for(_is_param("MIS_TAKEOFF_ALT"), service=srv._service)
    assert reply is not None, "no PARAM_VALUE answer after the hostile batch"
    assert finite(reply.param_value)


# ------------------------------------------------------------------------------ server in its thread


@pytest.fixture(scope="module")
def live_sitl():
    with SitlThread(speed=1.0, gcs=False) as sitl:
        peer = Peer(sitl.client_port, ("127.0.0.1", sitl.sitl_port))
        try:
            yield sitl, peer
        finally:
            peer.close()


@fuzz_settings("sitl_thread")
@given(data=st.data())
@fuzz_target("sitl_thread")
def test_live_sitl_thread_counts_garbage_and_still_answers(live_sitl, data):
    sitl, peer = live_sitl
    srv = sitl.server
    batch = data.draw(st.lists(hostile_datagram(peer.mav), min_size=1, max_size=8))
    before = srv.drop_counters()
    errors0 = before["rx_handler_error"]
    for dgram in batch:
        peer.send(dgram)
    peer.send(peer.param_request(b"COM_OF_LOSS_T"))
    assert peer.wait_for(_is_param("COM_OF_LOSS_T")) is not None, "no PARAM_VALUE from the live SITL"
    # the acknowledgement of our request and the HEARTBEAT after it (found by the bench: a periodic
    # HEARTBEAT, or the acknowledgement of a hostile frame's own REQUEST_MESSAGE, came before the
    # request had been read), in one wait (a wait drops what follows the message it wanted).
    # Unacknowledged, the command is sent again, as the command protocol has a ground station do.
    acks = []

    def heartbeat_after_ack(m) -> bool:
        if (m.get_type() == "COMMAND_ACK" and m.command == MAV.MAV_CMD_REQUEST_MESSAGE
                and (m.target_system, m.target_component) == (255, MARKER_COMPONENT)):
            acks.append(m)
        return bool(acks) and m.get_type() == "HEARTBEAT"

    hb = None
    for _ in range(COMMAND_ATTEMPTS):
        peer.send(peer.heartbeat_request())
        hb = peer.wait_for(heartbeat_after_ack, timeout_s=REPLY_WAIT_S / COMMAND_ATTEMPTS)
        if hb is not None:
            break
        event("sitl thread: request_message sent again")
    assert acks and acks[0].result == MAV.MAV_RESULT_ACCEPTED, "no COMMAND_ACK from the live SITL"
    assert hb is not None and hb.autopilot == MAV.MAV_AUTOPILOT_PX4, "no HEARTBEAT from the live SITL"
    after = srv.drop_counters()
    assert sitl.thread.is_alive()
    assert after["rx_handler_error"] == errors0, srv.last_handler_error
    assert after["rx_datagrams"] - before["rx_datagrams"] >= len(batch) + 2
    nonempty = sum(1 for d in batch if d)
    assert _total(after) - _total(before) >= nonempty + 2
