"""MAVLink 2 message signing for flightctl's links (pymavlink's implementation, one fix).

The secret key is the 32-byte key PX4 and MAVSDK use: a file of exactly those 32 bytes, or PX4's
own ``mavlink/mavlink-signing-key.bin`` (the key followed by its 8-byte little-endian timestamp).
With a key, a link signs everything it sends (its own link id, a timestamp in 10 us units since
2015-01-01 that follows the wall clock and never repeats) and drops, and counts, every frame that
is unsigned, badly signed or replayed.
"""

from __future__ import annotations

import time
from pathlib import Path

from flightctl.mavlink.codec import MAV

KEY_BYTES = 32
PX4_KEY_FILE_BYTES = KEY_BYTES + 8  # key + uint64 timestamp (PX4's mavlink-signing-key.bin)
MAVLINK_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z


class SigningKeyError(ValueError):
    """A key file that cannot be used (one line)."""


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret from a raw key file or PX4's 40-byte key file."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: cannot read ({exc.strerror or exc})") from None
    if len(data) not in (KEY_BYTES, PX4_KEY_FILE_BYTES):
        raise SigningKeyError(f"signing key {path}: {len(data)} bytes; expected the {KEY_BYTES}-byte secret "
                              f"(or PX4's {PX4_KEY_FILE_BYTES}-byte mavlink-signing-key.bin)")
    key = data[:KEY_BYTES]
    if key == bytes(KEY_BYTES):
        raise SigningKeyError(f"signing key {path}: all zeros (MAVLink's 'signing off' key)")
    return key


def timestamp_now() -> int:
    """MAVLink signing time: 10 microsecond units since 2015-01-01 UTC."""
    return int((time.time() - MAVLINK_EPOCH_S) * 1e5)


def sign_outgoing(mav: MAV.MAVLink, key: bytes, link_id: int) -> None:
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = timestamp_now()


def require_signed(mav: MAV.MAVLink, key: bytes) -> None:
    """Accept only frames signed with ``key`` (unsigned ones are rejected, not let through)."""
    mav.signing.secret_key = key
    mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
    mav.signing.timestamp = timestamp_now()


def keep_time(mav: MAV.MAVLink) -> None:
    """Before signing a frame: pymavlink only counts its timestamp up by one per frame, so set it
    to the wall clock whenever that is ahead (it must still never go backwards)."""
    mav.signing.timestamp = max(mav.signing.timestamp, timestamp_now())


def rejected(mav: MAV.MAVLink) -> tuple[int, int]:
    """(unsigned, badly signed or replayed) frames ``mav`` has dropped."""
    s = mav.signing
    return s.reject_count - s.badsig_count, s.badsig_count
