"""flightctl's MAVLink link and telemetry under hostile bytes (no sockets: bytes go to feed()).

``MavlinkLink.feed`` with a real ``TelemetryReader`` as its callback, as the runtime wires them:
random bytes, valid frames of every message type with NaN/inf/huge field values, frames with a
correct CRC around random payloads, and their truncations, bit flips and wrong length bytes,
fed as UDP datagrams or as a byte stream split anywhere; unsigned and with a signing key.

Invariants: feed() never raises and the reader never raises (the link would count a consumer
exception as rx_bad and carry on, which would hide a telemetry bug, so the callback records
them); every dispatched message is counted in rx_messages; in datagram mode every non-empty
datagram is counted somewhere (a message, rx_bad, or a signing reject); counters never exceed
the bytes fed; the Telemetry never holds a non-finite attitude, position or thrust; and a good
frame sent after any datagram is parsed (a hostile datagram cannot swallow the next one).
With a key, no message of a known type reaches the reader unless signed with that key.
"""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from flightctl.mavlink import signing
from flightctl.mavlink.codec import MAV, new_mavlink
from flightctl.mavlink.link import MavlinkLink
from flightctl.mavlink.telemetry import Telemetry, TelemetryReader

from .conftest import finite, fuzz_settings, fuzz_target
from .mavlink_frames import TELEMETRY_TYPES, message, mutated, pack, raw_payload_frame

KEY = bytes(range(1, 33))
WRONG_KEY = bytes(range(101, 133))
VEHICLE = (1, 1)  # the autopilot's system and component
US = (1, 191)


class Harness:
    """A link that was never opened, its reader, and a record of what reached the reader."""

    def __init__(self, key: bytes | None):
        self.tm = Telemetry()
        self.reader = TelemetryReader(self.tm, lambda: US)
        self.delivered: list = []
        self.errors: list = []
        self.link = MavlinkLink("udpin://127.0.0.1:14540", self._on_message, signing_key=key)
        self.fed_bytes = 0
        self.feeds = 0
        # the vehicle's own encoder (signed with the right key when the link wants one)
        self.vehicle = new_mavlink(*VEHICLE)
        if key is not None:
            signing.sign_outgoing(self.vehicle, key, 0)
        self.feed(pack(self.vehicle, MAV.MAVLink_heartbeat_message(
            MAV.MAV_TYPE_HEXAROTOR, MAV.MAV_AUTOPILOT_PX4, 0, 0, MAV.MAV_STATE_STANDBY, 3)), datagram=True)
        assert (self.tm.system_id, self.tm.component_id) == VEHICLE

    def _on_message(self, msg, arrival_s):
        self.delivered.append(msg)
        try:
            self.reader.on_message(msg, arrival_s)
        except Exception as exc:  # noqa: BLE001 - recorded and asserted on
            self.errors.append(f"{msg.get_type()}: {exc!r}")
            raise

    def feed(self, data: bytes, datagram: bool) -> None:
        self.fed_bytes += len(data)
        self.feeds += 1
        self.link.feed(data, datagram=datagram)  # must never raise

    def rejected_signed(self) -> int:
        c = self.link.counters
        return c.rx_unsigned + c.rx_bad_signature

    def counted(self) -> int:
        c = self.link.counters
        return c.rx_messages + c.rx_bad + self.rejected_signed()

    def check(self) -> None:
        c, tm = self.link.counters, self.tm
        assert not self.errors, f"the telemetry reader raised: {self.errors[0]}"
        assert c.rx_messages == len(self.delivered), (c.rx_messages, len(self.delivered))
        assert c.rx_bytes == self.fed_bytes
        assert min(c.rx_messages, c.rx_bad, c.rx_unsigned, c.rx_bad_signature) >= 0
        # every message or reject is at least one byte, plus at most one torn frame per feed
        assert self.counted() <= self.fed_bytes + self.feeds, (self.counted(), self.fed_bytes, self.feeds)
        if tm.attitude is not None:
            a = tm.attitude
            assert finite(a.time_boot_s, a.roll_rad, a.pitch_rad, a.yaw_rad), a
        if tm.position is not None:
            p = tm.position
            assert finite(p.time_boot_s, p.x_m, p.y_m, p.z_m, p.vn_mps, p.ve_mps, p.vd_mps), p
        if tm.gps is not None:
            assert finite(tm.gps.time_boot_s, tm.gps.vn_mps, tm.gps.ve_mps), tm.gps
        if tm.autopilot_thrust is not None:
            assert finite(tm.autopilot_thrust) and 0.0 < tm.autopilot_thrust < 1.0
        assert finite(tm.vehicle_time_s) and tm.vehicle_time_s >= 0.0
        assert all(finite(v) for v in tm.params.values()), tm.params
        assert len(tm.statustext) <= 20 and all(isinstance(t, str) and "\x00" not in t for t in tm.statustext)
        assert (tm.system_id, tm.component_id) == VEHICLE  # nothing else can take the vehicle's place
        if self.link.signed:
            unsigned = [m for m in self.delivered if not m.get_type().startswith("UNKNOWN")
                        and not getattr(m, "_signed", False)]
            assert not unsigned, f"unsigned {unsigned[0].get_type()} reached the reader on a signing link"

    def probe(self) -> None:
        """A valid ATTITUDE from the vehicle, alone in a datagram: it must be dispatched."""
        before, bad = len(self.delivered), self.link.counters.rx_bad
        frame = pack(self.vehicle, MAV.MAVLink_attitude_message(1000, 0.1, -0.1, 0.5, 0.0, 0.0, 0.0))
        self.feed(frame, datagram=True)
        got = self.delivered[before:]
        assert len(got) == 1 and bytes(got[0].get_msgbuf()) == frame, \
            f"a good frame after that datagram was not parsed ({[m.get_type() for m in got]})"
        assert self.link.counters.rx_bad == bad


def _signers(key: bytes | None):
    """Encoders a frame may come from: the vehicle (signed when the link is), an unsigned one,
    one signing with the wrong key."""
    out = [new_mavlink(*VEHICLE), new_mavlink(255, 190), new_mavlink(*VEHICLE)]
    if key is not None:
        signing.sign_outgoing(out[0], key, 0)
    signing.sign_outgoing(out[2], WRONG_KEY, 0)
    return out


@st.composite
def frame_bytes(draw, key: bytes | None):
    kind = draw(st.sampled_from(["valid", "valid", "telemetry", "payload", "random", "mutated", "mutated"]))
    if kind == "random":
        return draw(st.binary(max_size=300))
    if kind == "payload":
        return draw(raw_payload_frame(system=draw(st.sampled_from([None, VEHICLE[0]])),
                                      component=draw(st.sampled_from([None, VEHICLE[1]]))))
    signers = _signers(key)
    mav = signers[draw(st.sampled_from([0, 0, 0, 1, 2]))]
    mav.seq = draw(st.integers(0, 255))
    msg = draw(message(TELEMETRY_TYPES if kind == "telemetry" else None))
    data = pack(mav, msg)
    if kind == "mutated":
        data = draw(mutated(data))
    return data


@st.composite
def datagrams(draw, key: bytes | None):
    """1-6 datagrams, each 1-4 frames (valid, mutated or garbage) glued together."""
    return draw(st.lists(st.lists(frame_bytes(key), min_size=1, max_size=4).map(b"".join), min_size=1, max_size=6))


def _run(key: bytes | None, chunks: list[bytes], as_stream: bool, cuts: list[int]) -> None:
    h = Harness(key)
    if as_stream:  # the same bytes as a TCP/serial stream, cut anywhere
        data = b"".join(chunks)
        points = sorted({c % (len(data) + 1) for c in cuts})
        pieces = [data[a:b] for a, b in zip([0, *points], [*points, len(data)])]
        for piece in pieces:
            h.feed(piece, datagram=False)
            h.check()
        return
    for dgram in chunks:
        before = h.counted()
        h.feed(dgram, datagram=True)
        h.check()
        if dgram:
            assert h.counted() > before, f"a {len(dgram)}-byte datagram vanished without being counted"
        h.probe()
        h.check()


@fuzz_settings("mavlink_link")
@given(chunks=datagrams(None), as_stream=st.booleans(), cuts=st.lists(st.integers(0, 10**6), max_size=8))
@fuzz_target("mavlink_link")
def test_link_and_telemetry_survive_hostile_bytes(chunks, as_stream, cuts):
    _run(None, chunks, as_stream, cuts)


@fuzz_settings("mavlink_link_signed")
@given(chunks=datagrams(KEY), as_stream=st.booleans(), cuts=st.lists(st.integers(0, 10**6), max_size=8))
@fuzz_target("mavlink_link_signed")
def test_signing_link_survives_hostile_bytes(chunks, as_stream, cuts):
    _run(KEY, chunks, as_stream, cuts)


def test_harness_catches_a_non_finite_attitude():
    """The invariants can fail: a Telemetry holding NaN is caught."""
    from flightctl.mavlink import codec

    h = Harness(None)
    h.tm.attitude = codec.Attitude(0.0, math.nan, 0.0, 0.0)
    try:
        h.check()
    except AssertionError:
        return
    raise AssertionError("check() accepted a NaN attitude")
