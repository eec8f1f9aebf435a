"""MAVLink 2 message signing, vehicle side: key file, signing clock, signature check.

* :func:`load_key_file` reads PX4's / MAVSDK's 32-byte secret key (or PX4's 40-byte
  ``mavlink-signing-key.bin``: key + little-endian uint64 timestamp).
* :class:`SigningConfig` is what the SITL shares between its links: the key, the timestamp
  lower bound from the key file and one replay table for the whole vehicle.
* :class:`ClockedSigning` is pymavlink's signing state with a timestamp that never lags the
  wall clock; :class:`SignedMAVLink` is pymavlink's ``MAVLink`` with a signature check that
  records a stream's timestamp only once the signature matched.
* :func:`signature_block` appends the 13-byte signature exactly as pymavlink does (for
  ``codec.FastFrame``).

Timestamps are MAVLink's: 10 us units since 2015-01-01 00:00:00 UTC, 48 bits on the wire.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as MAV  # noqa: E402

KEY_BYTES = 32
PX4_KEY_FILE_BYTES = 40          # PX4's mavlink-signing-key.bin: key + uint64 timestamp
EPOCH_2015_S = datetime(2015, 1, 1, tzinfo=timezone.utc).timestamp()
UNITS_PER_S = 100_000            # 10 us
MAX_TIMESTAMP = (1 << 48) - 1    # the signature carries the low 6 bytes
# a new stream may start at most this far behind our clock (pymavlink's and the C library's
# one minute): an old capture cannot open a stream the vehicle has not heard yet
NEW_STREAM_MAX_AGE = 60 * UNITS_PER_S
SIGNATURE_BYTES = 6
_LINK_AND_TIMESTAMP = struct.Struct("<BQ")     # packed, then cut to 1 + 6 bytes


class SigningKeyError(ValueError):
    """A key file that cannot be used (one-line message; the CLI exits with 2)."""


def timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """The wall clock in MAVLink signing units (10 us since 2015-01-01 UTC)."""
    return int((clock() - EPOCH_2015_S) * UNITS_PER_S)


def load_key_file(path) -> tuple[bytes, int]:
    """(secret key, timestamp lower bound) from a 32- or 40-byte key file."""
    try:
        with open(path, "rb") as f:
            data = f.read(PX4_KEY_FILE_BYTES + 1)     # bounded: never slurp a huge file
    except OSError as e:
        raise SigningKeyError(f"cannot read signing key {path}: {e.strerror or e}") from None
    if len(data) not in (KEY_BYTES, PX4_KEY_FILE_BYTES):
        size = f"{len(data)}" if len(data) <= PX4_KEY_FILE_BYTES else "more than 40"
        raise SigningKeyError(f"signing key {path}: {size} bytes; expected 32 (the key) or 40 "
                              "(PX4's mavlink-signing-key.bin: key + uint64 timestamp)")
    key, floor = data[:KEY_BYTES], int.from_bytes(data[KEY_BYTES:], "little")
    if not any(key):
        # PX4 and SETUP_SIGNING read an all-zero key as "signing off"; requiring signatures
        # made with a key everybody knows would only look secure
        raise SigningKeyError(f"signing key {path}: all zero (that means no signing)")
    if floor > MAX_TIMESTAMP:
        raise SigningKeyError(f"signing key {path}: timestamp {floor} does not fit 48 bits")
    return key, floor


@dataclass
class SigningConfig:
    """Signing for every link of one vehicle (all outgoing frames signed, all input checked)."""

    key: bytes
    floor_timestamp: int = 0             # e.g. PX4's key file: never sign below this
    clock: Callable[[], float] = time.time
    # (link id, system, component) -> last accepted timestamp, shared by every link and peer
    # parser: a frame captured on one link or from one address cannot be replayed via another
    streams: dict = field(default_factory=dict)

    @classmethod
    def from_file(cls, path) -> "SigningConfig":
        key, floor = load_key_file(path)
        return cls(key, floor)

    def apply(self, mav: MAV.MAVLink, link_id: int) -> None:
        """Make mav sign everything it packs and accept only correctly signed frames."""
        s = ClockedSigning(self.floor_timestamp, self.clock)
        s.secret_key = self.key
        s.link_id = link_id
        s.sign_outgoing = True
        s.allow_unsigned_callback = _reject_unsigned
        s.stream_timestamps = self.streams
        mav.signing = s


def _reject_unsigned(mav: MAV.MAVLink, msg_id: int) -> bool:
    return False          # signing is required: no message type is exempt (not even HEARTBEAT)


class ClockedSigning(MAV.MAVLinkSigning):
    """pymavlink's signing state whose ``timestamp`` reads max(stored, wall clock).

    pymavlink reads ``timestamp`` for every frame it signs and then adds one (so on its own it
    only counts frames); reading it here gives each frame max(previous + 1, now), whichever
    path signs it (pymavlink's ``pack`` or ``codec.FastFrame``)."""

    def __init__(self, floor_timestamp: int = 0, clock: Callable[[], float] = time.time):
        self._clock = clock
        self._stored = 0
        super().__init__()                 # sets timestamp = 0 through the property
        self._stored = floor_timestamp

    @property
    def timestamp(self) -> int:
        return max(self._stored, timestamp_now(self._clock))

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._stored = int(value)


class SignedMAVLink(MAV.MAVLink):
    """pymavlink's MAVLink with a signature check that cannot be poisoned by forged frames.

    pymavlink 2.4.50 stores a stream's timestamp before comparing the signature, so one forged
    frame stamped far ahead makes every genuine frame on that stream look old (denial of
    service). Here the signature is checked first; only a matching frame moves the stream on.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        s = self.signing
        digest = hashlib.sha256(s.secret_key + bytes(msgbuf[:-SIGNATURE_BYTES])).digest()
        if not hmac.compare_digest(digest[:SIGNATURE_BYTES], bytes(msgbuf[-SIGNATURE_BYTES:])):
            return False
        link_id = msgbuf[-(SIGNATURE_BYTES + 7)]
        timestamp = int.from_bytes(msgbuf[-(SIGNATURE_BYTES + 6):-SIGNATURE_BYTES], "little")
        stream = (link_id, srcSystem, srcComponent)
        last = s.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            return False                                   # replayed or reordered
        if last is None and timestamp + NEW_STREAM_MAX_AGE < s.timestamp:
            return False                                   # a new stream from an old capture
        s.stream_timestamps[stream] = timestamp
        # unlike pymavlink, our own timestamp is not pulled forward to the peer's: a peer with
        # a clock far ahead must not push the vehicle's clock (and the new-stream window) along
        return True


def signature_block(mav: MAV.MAVLink, frame: bytes) -> bytes:
    """The 13 bytes that follow a signed frame's CRC: link id, timestamp, signature.

    Same bytes and the same timestamp update as pymavlink's ``MAVLink_message.sign_packet``
    (the frame must carry ``MAVLINK_IFLAG_SIGNED``)."""
    s = mav.signing
    ts = s.timestamp
    link_ts = _LINK_AND_TIMESTAMP.pack(s.link_id, ts)[:7]
    s.timestamp = ts + 1
    sig = hashlib.sha256(s.secret_key + frame + link_ts).digest()[:SIGNATURE_BYTES]
    return link_ts + sig


def frame_is_signed(frame: bytes) -> bool:
    """True if a MAVLink 2 frame has the signed flag (MAVLink 1 frames cannot be signed)."""
    return (len(frame) > 2 and frame[0] == MAV.PROTOCOL_MARKER_V2
            and bool(frame[2] & MAV.MAVLINK_IFLAG_SIGNED))
