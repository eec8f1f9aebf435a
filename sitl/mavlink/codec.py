"""Pure MAVLink 2 codec (pymavlink common dialect): bytes <-> messages, no sockets.

* :func:`new_mavlink` gives an encoder/decoder ``MAVLink(file=None)``; encoding is
  ``mav.<msg>_encode(...).pack(mav)`` (bytes), decoding is ``parse_buffer``. With a
  :class:`~sitl.mavlink.signing.SigningConfig` it signs every frame it packs and accepts only
  correctly signed ones (the signing timestamp is the one use of a clock: the wall clock).
* :func:`parse_datagram_counts` decodes one UDP datagram and classifies what was wrong with
  it (bad CRC, garbage bytes, unsigned, bad signature); the parser is reset afterwards, so a
  torn or hostile datagram cannot corrupt the next one. :func:`parse_datagram` is the same
  with the older (messages, bad CRC, garbage) result.
* :func:`decode_attitude_target` / :func:`decode_position_target` turn offboard setpoints into
  plain tuples and reject NaN/inf or unsupported combinations with :class:`SetpointError`.

Quaternions are (w, x, y, z), FRD body -> NED world, as in the MAVLink messages.
"""

from __future__ import annotations

import math
import os
from collections import Counter

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from . import signing as _signing  # noqa: E402

try:        # the C CRC pymavlink itself uses when available; one call per frame
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover
    def _mcrf4xx(data: bytes, crc: int = 0xFFFF) -> int:
        c = mavlink2.x25crc(data)
        return c.crc

MAV = mavlink2
MAX_DATAGRAM_BYTES = 2048          # a MAVLink 2 frame is at most 280 bytes

# SET_ATTITUDE_TARGET type_mask bits
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_THRUST_BODY_SET = 32
ATT_IGNORE_THRUST = 64
ATT_IGNORE_ATTITUDE = 128

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
POS_IGNORE_X, POS_IGNORE_Y, POS_IGNORE_Z = 1, 2, 4
POS_IGNORE_VX, POS_IGNORE_VY, POS_IGNORE_VZ = 8, 16, 32
POS_IGNORE_AX, POS_IGNORE_AY, POS_IGNORE_AZ = 64, 128, 256
POS_FORCE_SET = 512
POS_IGNORE_YAW, POS_IGNORE_YAW_RATE = 1024, 2048
POS_IGNORE_ALL_POS = POS_IGNORE_X | POS_IGNORE_Y | POS_IGNORE_Z
POS_IGNORE_ALL_VEL = POS_IGNORE_VX | POS_IGNORE_VY | POS_IGNORE_VZ
POS_IGNORE_ALL_ACC = POS_IGNORE_AX | POS_IGNORE_AY | POS_IGNORE_AZ


class SetpointError(ValueError):
    """A setpoint that must be dropped (NaN, unsupported mask, bad frame)."""

    def __init__(self, reason: str, counter: str = "rx_bad_setpoint"):
        super().__init__(reason)
        self.counter = counter


def new_mavlink(system_id: int = 1, component_id: int = 1,
                signing: _signing.SigningConfig | None = None, link_id: int = 0) -> MAV.MAVLink:
    """A MAVLink 2 encoder/decoder with no file attached and robust parsing.

    With ``signing``: frames it packs are signed with ``link_id``, frames it parses must be
    signed with the key (others come back as BAD_DATA "Invalid signature")."""
    if signing is None:
        mav = MAV.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    else:
        mav = _signing.SignedMAVLink(None, srcSystem=system_id, srcComponent=component_id)
        signing.apply(mav, link_id)
    mav.robust_parsing = True
    return mav


def pack(mav: MAV.MAVLink, msg) -> bytes:
    """Frame a pymavlink message and advance the link's sequence number (pack() alone does not)."""
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


class FastFrame:
    """Precomputed MAVLink 2 framing for one fixed-size message type (the high-rate streams).

    Produces byte-identical frames to pymavlink's ``encode(...).pack(mav)``, signed when
    ``mav.signing.sign_outgoing`` (checked in tests/sitl/test_config_codec.py and
    test_signing.py) without building a message object each time: the payload struct, field
    order and CRC extra are looked up once. Arguments are in the order of pymavlink's
    ``<msg>_encode``; array fields as sequences.
    """

    def __init__(self, cls):
        self.msg_id = cls.id
        self.crc_extra = bytes([cls.crc_extra])
        self.struct = cls.unpacker
        self.perm = tuple(cls.fieldnames.index(n) for n in cls.ordered_fieldnames)
        # array fields (e.g. repr_offset_q[4]) are passed as sequences and flattened
        lengths = dict(zip(cls.fieldnames, cls.array_lengths))
        self.array_len = tuple(lengths[n] for n in cls.ordered_fieldnames)
        self.has_arrays = any(n > 0 for n in self.array_len)
        self._hdr = MAV.struct.Struct("<BBBBBBBHB")
        self._crc = MAV.struct.Struct("<H")

    def pack(self, mav: MAV.MAVLink, *args) -> bytes:
        if self.has_arrays:
            vals = []
            for i, n in zip(self.perm, self.array_len):
                if n:
                    vals.extend(args[i])
                else:
                    vals.append(args[i])
            payload = self.struct.pack(*vals)
        else:
            payload = self.struct.pack(*[args[i] for i in self.perm])
        n = len(payload)
        while n > 1 and payload[n - 1] == 0:      # MAVLink 2 trailing-zero truncation
            n -= 1
        payload = payload[:n]
        mid = self.msg_id
        signed = mav.signing.sign_outgoing
        flags = MAV.MAVLINK_IFLAG_SIGNED if signed else 0
        hdr = self._hdr.pack(MAV.PROTOCOL_MARKER_V2, n, flags, 0, mav.seq, mav.srcSystem,
                             mav.srcComponent, mid & 0xFFFF, mid >> 16)
        mav.seq = (mav.seq + 1) % 256
        body = hdr + payload
        crc = _mcrf4xx(body[1:] + self.crc_extra, 0xFFFF)
        frame = body + self._crc.pack(crc)
        return (frame + _signing.signature_block(mav, frame)) if signed else frame


FAST_ATTITUDE = FastFrame(MAV.MAVLink_attitude_message)
FAST_ATTITUDE_QUATERNION = FastFrame(MAV.MAVLink_attitude_quaternion_message)
FAST_LOCAL_POSITION_NED = FastFrame(MAV.MAVLink_local_position_ned_message)
FAST_GLOBAL_POSITION_INT = FastFrame(MAV.MAVLink_global_position_int_message)
FAST_SYSTEM_TIME = FastFrame(MAV.MAVLink_system_time_message)  # the stream and the lockstep terminator


def reset_parser(mav: MAV.MAVLink) -> None:
    """Drop any partial frame held by the parser (pymavlink keeps it across calls)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = MAV.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


def parse_datagram_counts(mav: MAV.MAVLink, data: bytes) -> tuple[list, Counter]:
    """Decode one datagram: (messages, Counter of rejects by drop counter name).

    Counter keys: rx_bad_crc, rx_garbage, rx_unsigned, rx_bad_signature (the last two only
    when the parser has a signing key)."""
    good: list = []
    counts: Counter = Counter()
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:                 # pymavlink raises on some malformed headers
        msgs = []
        counts["rx_garbage"] += 1
    for m in msgs:
        if m.get_type() == "BAD_DATA":
            counts[_reject_counter(m)] += 1
        else:
            good.append(m)
    # anything left over is an incomplete (torn or fake) frame
    if len(mav.buf) - mav.buf_index > 0:
        counts["rx_garbage"] += 1
    reset_parser(mav)
    return good, counts


def _reject_counter(bad) -> str:
    """The drop counter for one BAD_DATA from pymavlink's robust parser."""
    reason = getattr(bad, "reason", "")
    if "CRC" in reason or "crc" in reason:
        return "rx_bad_crc"
    if reason == "Invalid signature":
        # the same reason for "no signature" and "signature wrong / replayed": the signed flag
        # in the frame's own header tells them apart
        return "rx_bad_signature" if _signing.frame_is_signed(bad.data) else "rx_unsigned"
    return "rx_garbage"


def parse_datagram(mav: MAV.MAVLink, data: bytes) -> tuple[list, int, int]:
    """Decode one datagram: (messages, frames with bad CRC, other rejects and garbage)."""
    good, counts = parse_datagram_counts(mav, data)
    return good, counts["rx_bad_crc"], sum(counts.values()) - counts["rx_bad_crc"]


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


def decode_attitude_target(msg, prev_q: tuple, prev_thrust: float) -> tuple:
    """SET_ATTITUDE_TARGET -> ("attitude", q, thrust_norm, rate_ff or None).

    Honours type_mask: bit 128 keeps the previous attitude, 64 the previous thrust, bit 32 takes
    the collective from ``thrust_body`` (z, negated); rate bits 1/2/4 select the body-rate
    feed-forward. Raises SetpointError on NaN/inf in a used field or a zero quaternion.
    """
    mask = msg.type_mask
    q = prev_q
    if not mask & ATT_IGNORE_ATTITUDE:
        q = tuple(float(v) for v in msg.q)
        if not _finite(*q):
            raise SetpointError("NaN attitude", "rx_nan")
        n = math.sqrt(sum(v * v for v in q))
        if n < 0.5 or n > 2.0:
            raise SetpointError("quaternion not unit")
        q = tuple(v / n for v in q)
    thrust = prev_thrust
    if not mask & ATT_IGNORE_THRUST:
        if mask & ATT_THRUST_BODY_SET:
            tb = getattr(msg, "thrust_body", (0.0, 0.0, 0.0))
            if not _finite(*tb):
                raise SetpointError("NaN thrust_body", "rx_nan")
            thrust = -float(tb[2])
        else:
            thrust = float(msg.thrust)
        if not math.isfinite(thrust):
            raise SetpointError("NaN thrust", "rx_nan")
        thrust = min(max(thrust, 0.0), 1.0)
    rates = None
    if (mask & 7) != 7:
        r = [0.0, 0.0, 0.0]
        for i, (bit, val) in enumerate(((ATT_IGNORE_ROLL_RATE, msg.body_roll_rate),
                                        (ATT_IGNORE_PITCH_RATE, msg.body_pitch_rate),
                                        (ATT_IGNORE_YAW_RATE, msg.body_yaw_rate))):
            if not mask & bit:
                if not math.isfinite(val):
                    raise SetpointError("NaN body rate", "rx_nan")
                r[i] = float(val)
        rates = tuple(r)
    if mask & ATT_IGNORE_ATTITUDE and rates is None and mask & ATT_IGNORE_THRUST:
        raise SetpointError("setpoint ignores everything")
    return ("attitude", q, thrust, rates)


def decode_position_target(msg, current_yaw_rad: float) -> tuple:
    """SET_POSITION_TARGET_LOCAL_NED -> ("velocity", vel, yaw) or ("position", pos, vel_ff, yaw).

    Frames: MAV_FRAME_LOCAL_NED (1) and MAV_FRAME_BODY_NED (8: velocity rotated by the current
    heading). Acceleration/force-only setpoints are not supported (SetpointError).
    """
    mask = msg.type_mask
    frame = msg.coordinate_frame
    if frame not in (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_NED):
        raise SetpointError(f"unsupported frame {frame}", "rx_unsupported")
    yaw = None
    if not mask & POS_IGNORE_YAW:
        if not math.isfinite(msg.yaw):
            raise SetpointError("NaN yaw", "rx_nan")
        yaw = float(msg.yaw)
    use_pos = (mask & POS_IGNORE_ALL_POS) != POS_IGNORE_ALL_POS
    use_vel = (mask & POS_IGNORE_ALL_VEL) != POS_IGNORE_ALL_VEL
    vel = [0.0, 0.0, 0.0]
    for i, (bit, val) in enumerate(((POS_IGNORE_VX, msg.vx), (POS_IGNORE_VY, msg.vy),
                                    (POS_IGNORE_VZ, msg.vz))):
        if not mask & bit:
            if not math.isfinite(val):
                raise SetpointError("NaN velocity", "rx_nan")
            vel[i] = float(val)
    if frame == MAV.MAV_FRAME_BODY_NED:
        c, s = math.cos(current_yaw_rad), math.sin(current_yaw_rad)
        vel = [c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]]
    if use_pos:
        pos = [math.nan, math.nan, math.nan]
        for i, (bit, val) in enumerate(((POS_IGNORE_X, msg.x), (POS_IGNORE_Y, msg.y),
                                        (POS_IGNORE_Z, msg.z))):
            if not mask & bit:
                if not math.isfinite(val):
                    raise SetpointError("NaN position", "rx_nan")
                pos[i] = float(val)
        return ("position", tuple(pos), tuple(vel), yaw)
    if use_vel:
        return ("velocity", tuple(vel), yaw)
    raise SetpointError("acceleration/force setpoints are not supported", "rx_unsupported")


def target_matches(msg, system_id: int, component_id: int = 1) -> bool:
    """True if a message addresses us (0 = broadcast) or carries no target at all."""
    ts = getattr(msg, "target_system", None)
    if ts is None:
        return True
    if ts not in (0, system_id):
        return False
    tc = getattr(msg, "target_component", 0)
    return tc in (0, component_id)
