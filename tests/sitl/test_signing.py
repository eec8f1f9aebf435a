"""MAVLink 2 signing (``sitl --signing-key FILE``): a real SITL over real UDP, pymavlink clients.

With a key the SITL signs every frame (offboard link id 0, GCS link id 1, wall-clock
timestamps) and drops every frame that is unsigned, wrongly signed or replayed. Waits poll a
condition against a wall deadline (never a fixed sleep); the deadlines are headroom only.
"""

from __future__ import annotations

import hashlib
import select
import socket
import subprocess
import sys
import time
from collections import Counter

import pytest

from sitl.mavlink import codec, signing
from sitl.client import LockstepClient
from sitl.mavlink.codec import MAV
from sitl.autopilot.commander import custom_mode_of
from sitl.runner import SitlThread

pytestmark = pytest.mark.sitl

KEY = hashlib.sha256(b"sitl signing test key").digest()
WRONG_KEY = hashlib.sha256(b"somebody else's key").digest()
CLIENT_LINK_ID = 2            # the clients' own signing stream (any id; not the SITL's 0 / 1)
WALL_S = 10.0                 # deadline for anything the SITL answers within milliseconds
CLOCK_SLACK_S = 5.0           # SITL signature timestamps vs this process's wall clock
SIGNED_FRAME_EXTRA = MAV.MAVLINK_SIGNATURE_BLOCK_LEN


# ------------------------------------------------------------------------------ helpers
def sign(mav: MAV.MAVLink, key: bytes = KEY, link_id: int = CLIENT_LINK_ID,
         timestamp: int | None = None) -> MAV.MAVLink:
    """Make a plain pymavlink MAVLink sign what it packs (what MAVSDK / a GCS does)."""
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing.timestamp_now() if timestamp is None else timestamp
    return mav


def verifier(key: bytes = KEY) -> MAV.MAVLink:
    """A plain pymavlink parser that only accepts frames signed with key."""
    rx = MAV.MAVLink(None)
    rx.robust_parsing = True
    rx.signing.secret_key = key
    rx.signing.allow_unsigned_callback = lambda mav, msg_id: False
    return rx


def write_key(tmp_path, data: bytes, name: str = "key.bin"):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def frame_link_and_timestamp(frame: bytes) -> tuple[int, int]:
    """(link id, timestamp) from a signed frame's 13-byte signature block."""
    block = frame[-SIGNED_FRAME_EXTRA:]
    return block[0], int.from_bytes(block[1:7], "little")


class Peer:
    """A pymavlink endpoint on its own UDP socket: sends to one SITL port, collects replies.

    Everything it receives is parsed with the right key (``rejected`` counts what did not
    verify); ``tx`` signs with ``key`` (None: unsigned)."""

    def __init__(self, dest_port: int, bind_port: int = 0, key: bytes | None = KEY,
                 link_id: int = CLIENT_LINK_ID):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", dest_port)
        self.tx = MAV.MAVLink(None, 255, 190)
        if key is not None:
            sign(self.tx, key, link_id)
        self.rx = verifier()
        self.rejected: Counter = Counter()
        self.received: list = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> bytes:
        data = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) % 256
        self.send_raw(data)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def _read(self, timeout_s: float) -> list:
        r, _, _ = select.select([self.sock], [], [], max(timeout_s, 0.0))
        out = []
        while r:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            msgs, rejects = codec.parse_datagram_counts(self.rx, data)
            self.rejected.update(rejects)
            out.extend(msgs)
        self.received.extend(out)
        return out

    def drain(self) -> list:
        """What has already arrived (no waiting)."""
        return self._read(0.0)

    def wait_for(self, predicate, timeout_s: float = WALL_S, include_seen: bool = False):
        """The first message received from now on (include_seen: or already) that satisfies
        predicate; None on timeout."""
        if include_seen:
            for m in self.received:
                if predicate(m):
                    return m
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self._read(deadline - time.monotonic()):
                if predicate(m):
                    return m
        return None


def is_type(name: str, **fields):
    return lambda m: m.get_type() == name and all(getattr(m, k) == v for k, v in fields.items())


def wait_counter(server, name: str, value: int, timeout_s: float = WALL_S) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and server.drop_counters()[name] < value:
        time.sleep(0.005)                 # polling another thread's counter, not a fixed wait
    return server.drop_counters()[name]


def signed_sitl(tmp_path, key_bytes: bytes = KEY, **kw) -> SitlThread:
    kw.setdefault("speed", 10.0)          # free run, slow enough that clients drain everything
    return SitlThread(extra_args=["--signing-key", str(write_key(tmp_path, key_bytes))], **kw)


def read_param(peer: Peer, name: str, system_id: int = 1):
    peer.send(peer.tx.param_request_read_encode(system_id, 1, name.encode(), -1))
    m = peer.wait_for(is_type("PARAM_VALUE", param_id=name))
    return None if m is None else m.param_value


def wait_past_settle(peer: Peer) -> None:
    """Simulated time past the first second, when arming is no longer refused as unsettled."""
    assert peer.wait_for(lambda m: getattr(m, "time_boot_ms", 0) > 1200) is not None


# ------------------------------------------------------------------------------ pure codec
def test_signed_fast_frames_are_byte_identical_to_pymavlink():
    ts = 0x0123_4567_89AB                  # fixed timestamp: the two encoders must agree exactly
    cases = [
        (codec.FAST_ATTITUDE, "attitude_encode", (1234, 0.1, -0.2, 0.3, 0.0, 0.5, 0.0)),
        (codec.FAST_ATTITUDE_QUATERNION, "attitude_quaternion_encode",
         (7, 0.9, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03, (0.0, 0.0, 0.0, 0.0))),
        (codec.FAST_LOCAL_POSITION_NED, "local_position_ned_encode",
         (99, 1.0, -2.0, -5.0, 0.1, 0.0, 0.0)),
        (codec.FAST_GLOBAL_POSITION_INT, "global_position_int_encode",
         (5, 473977420, 85455940, 488000, 5000, 10, -20, 0, 9000)),
    ]
    a = sign(MAV.MAVLink(None, 3, 1), KEY, 1, ts)
    b = sign(MAV.MAVLink(None, 3, 1), KEY, 1, ts)
    a.seq = b.seq = 250                    # wraps past 255 during the cases
    rx = verifier()
    for fast, enc, args in cases:
        x = fast.pack(a, *args)
        y = getattr(b, enc)(*args).pack(b)
        b.seq = (b.seq + 1) % 256          # pymavlink's pack() leaves seq to the caller
        assert x == y
        assert x[2] & MAV.MAVLINK_IFLAG_SIGNED
        assert frame_link_and_timestamp(x) == (1, a.signing.timestamp - 1)
        m = rx.parse_buffer(x)[0]
        assert m.get_type() != "BAD_DATA" and m.get_signed()
    assert (a.seq, a.signing.timestamp) == (b.seq, b.signing.timestamp) == (254, ts + 4)


def test_sitl_encoders_sign_by_the_clock_on_both_paths():
    """codec.new_mavlink with a key: FastFrame and pymavlink's pack() both take
    max(previous + 1, now); a key file's timestamp is a lower bound."""
    floor = signing.timestamp_now() + 86400 * signing.UNITS_PER_S     # a day ahead
    cfg = signing.SigningConfig(KEY, floor)
    a, b = codec.new_mavlink(1, 1, cfg, 1), codec.new_mavlink(1, 1, cfg, 1)
    args = (5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    assert codec.FAST_ATTITUDE.pack(a, *args) == codec.pack(b, b.attitude_encode(*args))
    now_cfg = signing.SigningConfig(KEY)
    c = codec.new_mavlink(1, 1, now_cfg, 0)
    stamps = []
    for i in range(50):
        frame = (codec.FAST_ATTITUDE.pack(c, *args) if i % 2
                 else codec.pack(c, c.heartbeat_encode(13, 12, 0, 0, 0)))
        stamps.append(frame_link_and_timestamp(frame)[1])
    assert all(t1 > t0 for t0, t1 in zip(stamps, stamps[1:]))
    assert abs(stamps[-1] / signing.UNITS_PER_S + signing.EPOCH_2015_S - time.time()) < 1.0


def test_parser_classifies_unsigned_bad_signature_and_replay():
    cfg = signing.SigningConfig(KEY)
    rx = codec.new_mavlink(0, 0, cfg)
    good = sign(MAV.MAVLink(None, 255, 190))
    frame = good.param_request_read_encode(1, 1, b"X", -1).pack(good)
    assert codec.parse_datagram_counts(rx, frame)[0][0].get_signed()
    plain = MAV.MAVLink(None, 255, 190)
    forged = sign(MAV.MAVLink(None, 255, 190), WRONG_KEY)
    for data, counter in ((frame, "rx_bad_signature"),             # replay
                          (plain.param_request_read_encode(1, 1, b"X", -1).pack(plain),
                           "rx_unsigned"),
                          (forged.param_request_read_encode(1, 1, b"X", -1).pack(forged),
                           "rx_bad_signature")):
        msgs, counts = codec.parse_datagram_counts(rx, data)
        assert msgs == [] and counts == Counter({counter: 1})
    # a second parser (another peer address) shares the replay table: no replay through it
    assert codec.parse_datagram_counts(codec.new_mavlink(0, 0, cfg), frame)[0] == []
    # an old capture cannot open a new stream (more than a minute behind the clock)
    old = sign(MAV.MAVLink(None, 7, 1), timestamp=signing.timestamp_now()
               - 2 * signing.NEW_STREAM_MAX_AGE)
    assert codec.parse_datagram_counts(rx, old.heartbeat_encode(6, 8, 0, 0, 0).pack(old))[0] == []


def test_forged_future_timestamp_does_not_poison_the_stream():
    """pymavlink 2.4.50 records the timestamp before checking the signature; we must not."""
    rx = codec.new_mavlink(0, 0, signing.SigningConfig(KEY))
    hour = 3600 * signing.UNITS_PER_S
    genuine = sign(MAV.MAVLink(None, 255, 190))
    for _ in range(2):                      # first on a new stream, then on a known one
        forger = sign(MAV.MAVLink(None, 255, 190), WRONG_KEY,
                      timestamp=signing.timestamp_now() + hour)
        f = forger.heartbeat_encode(6, 8, 0, 0, 0).pack(forger)
        assert codec.parse_datagram_counts(rx, f)[1] == Counter({"rx_bad_signature": 1})
        g = genuine.heartbeat_encode(6, 8, 0, 0, 0).pack(genuine)
        assert len(codec.parse_datagram_counts(rx, g)[0]) == 1


# ------------------------------------------------------------------------------ key files
def test_key_file_formats(tmp_path):
    assert signing.load_key_file(write_key(tmp_path, KEY)) == (KEY, 0)
    px4 = KEY + (123456789).to_bytes(8, "little")
    assert signing.load_key_file(write_key(tmp_path, px4, "px4.bin")) == (KEY, 123456789)


def _run_sitl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl", "--speed", "max", "--duration", "0.3",
                           "--no-gcs", "--offboard-port", "0", "--bind", "127.0.0.1", *args],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("name,data", [("short", KEY[:31]), ("long", KEY + bytes(9)),
                                       ("zero", bytes(32)), ("missing", None),
                                       ("directory", "dir")],
                         ids=["31-bytes", "41-bytes", "all-zero", "missing", "directory"])
def test_bad_key_file_is_a_one_line_error_and_exit_2(tmp_path, name, data):
    if data is None:
        path = tmp_path / "nokey.bin"
    elif data == "dir":
        path = tmp_path
    else:
        path = write_key(tmp_path, data)
    out = _run_sitl("--signing-key", str(path))
    print(f"\n{name}: {out.stderr.strip()}")
    assert out.returncode == 2
    assert out.stdout == ""                               # never got as far as the ports
    lines = out.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("sitl: ") and str(path) in lines[0]


@pytest.mark.parametrize("data", [KEY, KEY + bytes(8)], ids=["32-bytes", "px4-40-bytes"])
def test_good_key_file_runs_and_reports_the_new_counters(tmp_path, data):
    out = _run_sitl("--signing-key", str(write_key(tmp_path, data)))
    assert out.returncode == 0, out.stderr
    ready, summary = out.stdout.splitlines()
    assert ready.startswith("SITL ready") and "signing required" in ready
    assert "'rx_unsigned': 0" in summary and "'rx_bad_signature': 0" in summary


# ------------------------------------------------------------------------------ over UDP
def test_signed_client_flies_in_lockstep(sitl_factory, tmp_path):
    """Signed telemetry, acknowledged commands, and one 20 ms step per signed setpoint."""
    sitl = sitl_factory(speed="max", lockstep=True, gcs=False, lockstep_timeout_s=3.0,
                        extra_args=["--signing-key", str(write_key(tmp_path, KEY))])
    seen: Counter = Counter()
    batch_ms: list = []

    class Recording(LockstepClient):
        def _on(self, m):
            seen[(m.get_type(), m.get_signed(), getattr(m, "_link_id", None))] += 1
            if m.get_type() == "SYSTEM_TIME":
                batch_ms.append(m.time_boot_ms)
            return super()._on(m)

    with Recording(sitl.client_port, sitl.system_id) as c:
        sign(c.mav)                          # signs what it sends, verifies what it receives
        c.mav.signing.allow_unsigned_callback = lambda mav, msg_id: False
        c.wait_connected()
        c.run_for(1.2)
        c.set_param("MIS_TAKEOFF_ALT", 3.0)
        assert c.params.get("MIS_TAKEOFF_ALT") == 3.0
        assert c.arm() == MAV.MAV_RESULT_ACCEPTED
        assert c.takeoff() == MAV.MAV_RESULT_ACCEPTED
        assert c.wait_until(lambda c: c.mode == custom_mode_of("AUTO.LOITER")
                            and c.position_ned_m[2] < -2.6, 15.0)
        c.attitude_setpoint(0.0, 0.0, 0.0, 0.305)
        assert c.set_mode("OFFBOARD") == MAV.MAV_RESULT_ACCEPTED
        batch_ms.clear()
        c.run_for(1.0)
        assert c.armed and c.mode == custom_mode_of("OFFBOARD")
    steps = sorted(set(batch_ms))            # a re-sent terminator repeats its stamp
    print(f"\nsigned lockstep: {len(steps)} steps {steps[0]}..{steps[-1]} ms, "
          f"{sum(seen.values())} signed frames received")
    assert len(steps) >= 50 and all(b - a == 20 for a, b in zip(steps, steps[1:])), steps
    assert seen[("HEARTBEAT", True, 0)] > 0 and seen[("COMMAND_ACK", True, 0)] >= 3
    assert all(signed and link == 0 for (_, signed, link) in seen), seen


@pytest.mark.parametrize("key,counter", [(None, "rx_unsigned"), (WRONG_KEY, "rx_bad_signature")],
                         ids=["unsigned", "wrong-key"])
def test_client_without_the_key_is_ignored_and_counted(tmp_path, key, counter):
    with signed_sitl(tmp_path, gcs=False) as sitl:
        # the intruder listens where the SITL sends, so it sees the telemetry (and any reply)
        intruder = Peer(sitl.sitl_port, bind_port=sitl.client_port, key=key)
        good = Peer(sitl.sitl_port)
        try:
            wait_past_settle(intruder)
            tx = intruder.tx
            frames = [
                tx.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                       0, 0, 0),
                tx.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 9.0, MAV.MAV_PARAM_TYPE_REAL32),
                tx.heartbeat_encode(6, 8, 0, 0, 0),
            ] + [tx.set_attitude_target_encode(0, 1, 1, 7, (1, 0, 0, 0), 0, 0, 0, 0.5)] * 3
            for m in frames:
                intruder.send(m)
            # barrier: the SITL reads its socket in order, so once this signed request is
            # answered the intruder's frames have been handled (and any reply already sent)
            assert read_param(good, "MIS_TAKEOFF_ALT") == 2.5
            intruder.drain()
            assert not [m for m in intruder.received if m.get_type() in ("COMMAND_ACK",
                                                                         "PARAM_VALUE")]
            d = sitl.server.drop_counters()
            assert d[counter] == len(frames) and d["rx_unsigned"] + d["rx_bad_signature"] == \
                len(frames)
            assert not sitl.server.ap.armed and sitl.server.ap.mode == "AUTO.LOITER"
            hb = intruder.wait_for(is_type("HEARTBEAT"))
            assert not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
            label = {"rx_unsigned": "unsig", "rx_bad_signature": "badsig"}[counter]
            # the periodic report (at most once per simulated second) catches up with the count
            report = intruder.wait_for(lambda m: m.get_type() == "STATUSTEXT"
                                       and m.text.startswith("rx drop")
                                       and f"{label}={len(frames)}" in m.text.split(),
                                       include_seen=True)
            assert report is not None, [m.text for m in intruder.received
                                        if m.get_type() == "STATUSTEXT"]
            # the control: the same command, signed, is accepted at this point
            good.send(good.tx.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                                  0, 0, 0, 0, 0, 0))
            ack = good.wait_for(is_type("COMMAND_ACK"))
            assert ack is not None and ack.result == MAV.MAV_RESULT_ACCEPTED
            assert intruder.rejected == Counter() and good.rejected == Counter()
        finally:
            intruder.close()
            good.close()


def test_replayed_signed_frame_is_dropped(tmp_path):
    """A captured PARAM_SET sent again (same address, another address, the other link)."""
    with signed_sitl(tmp_path, gcs=True) as sitl:
        peer, other = Peer(sitl.sitl_port), Peer(sitl.sitl_port, key=None)
        try:
            captured = peer.send(peer.tx.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 7.0,
                                                          MAV.MAV_PARAM_TYPE_REAL32))
            assert peer.wait_for(is_type("PARAM_VALUE", param_value=7.0)) is not None
            peer.send(peer.tx.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 3.0,
                                               MAV.MAV_PARAM_TYPE_REAL32))
            assert peer.wait_for(is_type("PARAM_VALUE", param_value=3.0)) is not None
            peer.send_raw(captured)
            other.send_raw(captured)
            other.sock.sendto(captured, ("127.0.0.1", sitl.gcs_port))
            assert wait_counter(sitl.server, "rx_bad_signature", 3) == 3
            assert read_param(peer, "MIS_TAKEOFF_ALT") == 3.0
            assert sitl.server.ap.params["MIS_TAKEOFF_ALT"] == 3.0
            sevens = [m for m in peer.received + other.drain()
                      if m.get_type() == "PARAM_VALUE" and m.param_value == 7.0]
            assert len(sevens) == 1                  # the answer to the original only
            assert sitl.server.drop_counters()["rx_unsigned"] == 0
        finally:
            peer.close()
            other.close()


def test_forged_frame_an_hour_ahead_does_not_lock_out_the_genuine_client(tmp_path):
    """A wrong-key frame on the genuine client's own stream (same address, link id, system,
    component) stamped an hour ahead: the genuine client's next frames are still accepted."""
    hour = 3600 * signing.UNITS_PER_S
    with signed_sitl(tmp_path, gcs=False) as sitl:
        genuine = Peer(sitl.sitl_port)
        try:
            for n in (1, 2):                # before the stream exists, then once it does
                forger = sign(MAV.MAVLink(None, 255, 190), WRONG_KEY,
                              timestamp=signing.timestamp_now() + hour)
                genuine.send_raw(forger.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1)
                                 .pack(forger))
                assert read_param(genuine, "COM_OF_LOSS_T") == 1.0
                assert sitl.server.drop_counters()["rx_bad_signature"] == n
        finally:
            genuine.close()


@pytest.mark.parametrize("floor_s", [None, 86400.0], ids=["key-32", "px4-key-a-day-ahead"])
def test_outgoing_signatures_follow_the_clock_per_link(tmp_path, floor_s):
    """Offboard link id 0, GCS link id 1; timestamps strictly increasing per link and within
    seconds of the wall clock (or of the PX4 key file's timestamp when that is ahead)."""
    key_bytes = KEY
    if floor_s is not None:
        floor = signing.timestamp_now() + int(floor_s * signing.UNITS_PER_S)
        key_bytes = KEY + floor.to_bytes(8, "little")
    with signed_sitl(tmp_path, key_bytes, gcs=True) as sitl:
        links = {0: Peer(sitl.sitl_port, bind_port=sitl.client_port, key=None),
                 1: Peer(sitl.gcs_port, bind_port=sitl.gcs_client_port, key=None)}
        try:
            for want_link, peer in links.items():
                frames = []
                deadline = time.monotonic() + WALL_S
                types: set = set()
                # both paths: FastFrame (ATTITUDE) and pymavlink's pack (HEARTBEAT, 1 Hz sim)
                while ((len(frames) < 200 or not types >= {"ATTITUDE", "HEARTBEAT"})
                       and time.monotonic() < deadline):
                    new = peer._read(deadline - time.monotonic())
                    frames += [(m, time.time()) for m in new]
                    types |= {m.get_type() for m in new}
                assert len(frames) >= 200 and types >= {"ATTITUDE", "HEARTBEAT"}
                assert peer.rejected == Counter()
                stamps = []
                for m, wall in frames:
                    link, ts = frame_link_and_timestamp(bytes(m.get_msgbuf()))
                    assert m.get_signed() and link == want_link
                    ref = wall + (floor_s or 0.0)
                    assert abs(ts / signing.UNITS_PER_S + signing.EPOCH_2015_S - ref) \
                        < CLOCK_SLACK_S
                    stamps.append(ts)
                assert all(b > a for a, b in zip(stamps, stamps[1:]))
        finally:
            for p in links.values():
                p.close()

